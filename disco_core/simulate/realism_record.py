"""What the realism stage (:mod:`.realism`) changed, measured against the truth (DESIGN.md "Ground truth
and honesty"; paper §4.4): pose, projector and reprojection errors, the record's headline numbers and
the few lines ``disco simulate`` prints.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.frames import Camera, Projector, projector_lab_to_world
from ..geometry.mesh import Mesh


def pose_errors(cams: list[Camera], true: list[Camera], mesh: Mesh, camera_index: list[int]) -> dict:
    """Per view: the object's centre in the estimated vs the true camera frame (mm, as
    :func:`~disco_core.calibrate.silhouette.pose_error`), the rotation between them (deg), and where
    the truth's vertices land in the image (px, each camera with its own K): a depth error that
    matches a focal-length error moves the centre but hardly a pixel."""
    from ..calibrate.silhouette import pose_error

    e = np.array([pose_error(a, b, mesh) for a, b in zip(cams, true)]).reshape(-1, 2)
    px = np.array([np.linalg.norm(a.project(mesh.vertices)[0] - b.project(mesh.vertices)[0], axis=1)
                   for a, b in zip(cams, true)])
    per_cam = {}
    for ci in sorted(set(camera_index)):
        sel = np.array(camera_index) == ci
        per_cam[str(ci)] = {"position_mm_max": float(e[sel, 0].max()), "rotation_deg_max": float(e[sel, 1].max()),
                            "reprojection_px_max": float(px[sel].max())}
    return {"position_mm": e[:, 0].tolist(), "rotation_deg": e[:, 1].tolist(),
            "reprojection_px_median": np.median(px, axis=1).tolist(),
            "reprojection_px_max": px.max(axis=1).tolist(),
            "position_mm_max": float(e[:, 0].max()), "rotation_deg_max": float(e[:, 1].max()),
            "position_mm_median": float(np.median(e[:, 0])), "reprojection_px_median_all": float(np.median(px)),
            "reprojection_px_max_all": float(px.max()), "per_camera_position": per_cam}


def projector_errors(est: Projector, true: Projector, truth_dir: Path, manifest: dict, grid: np.ndarray) -> dict:
    """Position / rotation error of a lab-frame projector and the distance of its rays from the true
    laser hits (the error processing sees at the object)."""
    from ..calibrate.common import rotation_angle_deg
    from ..calibrate.projector import ray_distances

    d = []
    for i, vd in enumerate(manifest["views"]):
        hp = truth_dir / f"laser_hits_v{i:03d}.npy"
        if not hp.is_file():
            continue
        hits = np.load(hp, allow_pickle=False)
        lasers = np.asarray(vd["lasers"], np.int64)
        if len(hits) != len(lasers) or not len(lasers):
            continue
        pw = projector_lab_to_world(est, np.radians(float(vd["turntable_deg"])))
        d.append(ray_distances(pw, grid[lasers], hits))
    d = np.concatenate(d) if d else np.zeros(1)
    return {"position_mm": float(np.linalg.norm(est.position - true.position)),
            "rotation_deg": rotation_angle_deg(est.R, true.R),
            "ray_at_hits_mm_median": float(np.median(d)), "ray_at_hits_mm_p95": float(np.percentile(d, 95))}


def headline(rec: dict) -> dict:
    """The record's main numbers, flat (None where a step was off): ``focal_error_pct`` and
    ``principal_point_error_px`` (worst axis, signed), ``pose_position_mm`` / ``pose_rotation_deg``
    (worst view), ``pose_reprojection_px`` (median over views and vertices), ``projector_position_mm``,
    ``projector_ray_mm`` (median at the true hits), ``eta_relative_error``, ``scan_vertices``,
    ``scan_rms_mm``, ``scan_hausdorff_mm``, ``spacing_over_edge``, ``spots_seen_fraction``, ``seconds``."""
    def worst(v):
        return float(max(v, key=abs))

    i, p, q = rec.get("intrinsics"), rec.get("poses"), rec.get("projector")
    m, c = rec.get("mesh", {}), rec.get("spot_coverage", {})
    return {"focal_error_pct": worst(i["focal_error_pct"]) if i else None,
            "principal_point_error_px": worst(i["principal_point_error_px"]) if i else None,
            "pose_position_mm": p["registered"]["position_mm_max"] if p else None,
            "pose_rotation_deg": p["registered"]["rotation_deg_max"] if p else None,
            "pose_reprojection_px": p["registered"]["reprojection_px_median_all"] if p else None,
            "projector_position_mm": q["position_mm"] if q else None,
            "projector_ray_mm": q["ray_at_hits_mm_median"] if q else None,
            "eta_relative_error": rec.get("eta", {}).get("relative_error"),
            "scan_vertices": m["scan"]["vertices"] if m.get("scan") else None,
            "scan_rms_mm": m["distance"]["rms_mm"] if m.get("scan") else None,
            "scan_hausdorff_mm": m["distance"]["hausdorff_mm"] if m.get("scan") else None,
            "spacing_over_edge": c.get("spacing_over_edge"), "spots_seen_fraction": c.get("seen_fraction"),
            "seconds": rec.get("seconds", {}).get("total")}


def summary_lines(rec: dict) -> list[str]:
    """A short human summary of a realism record (what differs from the truth, by how much)."""
    out = ["realism stage (the capture differs from its truth; truth.json -> realism):"]
    m = rec.get("mesh", {})
    if m.get("scan"):
        s, t, d = m["scan"], m["truth"], m["distance"]
        out.append(f"  mesh: scan {s['vertices']} vertices, median edge {s['median_edge_mm']:.2f} mm "
                   f"({s['method']}) vs. truth {t['vertices']}, {t['median_edge_mm']:.2f} mm; distance RMS "
                   f"{d['rms_mm']:.3f} mm, Hausdorff {d['hausdorff_mm']:.3f} mm")
    if "intrinsics" in rec:
        i = rec["intrinsics"]
        out.append(f"  intrinsics: focal {max(abs(x) for x in i['focal_error_pct']):.3f} % off, principal point "
                   f"{max(abs(x) for x in i['principal_point_error_px']):.3f} px off ({i['images_used']} boards, "
                   f"RMS {i['rms_px']:.3f} px at {i['binning']}x)")
    if "poses" in rec:
        r, s0 = rec["poses"]["registered"], rec["poses"]["start"]
        out.append(f"  poses: {r['position_mm_max']:.3f} mm / {r['rotation_deg_max']:.3f} deg worst; the truth's "
                   f"vertices land {r['reprojection_px_median_all']:.2f} px "
                   f"(max {r['reprojection_px_max_all']:.2f} px) "
                   f"off (start {s0['position_mm_max']:.2f} mm / {s0['rotation_deg_max']:.2f} deg, "
                   f"{s0['reprojection_px_median_all']:.1f} px)")
    if "projector" in rec:
        q = rec["projector"]
        out.append(f"  projector: position {q['position_mm']:.3f} mm, rotation {q['rotation_deg']:.3f} deg off; its "
                   f"rays miss the true hits by {q['ray_at_hits_mm_median']:.3f} mm (median); {q['hits']} spots")
    e = rec.get("eta", {})
    if e.get("relative_error"):
        out.append(f"  eta: {e['manifest']:.4f} in the manifest, truth {e['true']:.4f} "
                   f"({100 * e['relative_error']:+.1f} %)")
    if "spot_coverage" in rec:
        from ..plan.spot_coverage import format_spot_coverage

        out += ["  " + s for s in format_spot_coverage(rec["spot_coverage"])[:2]]
    out.append(f"  {rec['seconds'].get('total', 0.0):.1f} s")
    return out
