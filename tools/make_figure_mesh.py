#!/usr/bin/env python3
"""Make ``disco_core/data/figure.ply``: a thin-limbed, four-legged animal figure (~70 mm long, legs
~5 mm thick, a 3 mm tail, 1.6 mm thin ears), our own CC0 test mesh for the texture atlas (paper §7:
"a texture atlas ... with a low guaranteed upper limit for texture stretch").

    python tools/make_figure_mesh.py                         # writes disco_core/data/figure.ply
    python tools/make_figure_mesh.py --out /tmp/f.ply --voxel 0.3 --vertices 8000 --noise 0.06

How (dev-only libraries: scikit-image for marching cubes, fast-simplification for the decimation;
the written PLY needs neither):

1. an implicit figure: the smooth union (polynomial smooth minimum, blend radius ``BLEND_MM``) of
   signed distances of ellipsoids (body, head, snout, hooves, ears) and capsules (neck, legs in two
   segments with a knee, tail in two segments); all in mm, +x forward, +z up, feet at z = 0;
2. marching cubes (Lewiner) of that field on a ``--voxel`` mm grid padded by 3 voxels, so the surface is
   closed;
3. quadric decimation to about ``--vertices`` vertices, then a few Taubin (lambda|mu) smoothing passes
   to even the triangles out;
4. scanner-like noise: every vertex moves along its normal by ``--noise`` mm times a seeded normal
   deviate (0.06 mm, about what a laser scanner leaves on a 70 mm object). Why: the smooth implicit
   surface is an easy case for xatlas (it meets a stretch bound of 2 at its second setting), while
   scans — the Cyberware horse of the research meshes among them — leave a few faces of otherwise
   good charts far over it; with the noise the figure fails the same way (best 2.30 of five
   ``max_cost`` settings, the horse 2.60), so it tests what real scans do;
5. checks: ``disco_core.geometry.mesh.check_mesh`` (manifold, no degenerate faces), watertight, one
   connected piece, positive volume (outward normals), Euler characteristic 2 (genus 0); written as a
   binary little-endian PLY with float32 xyz and int32 faces, read back with
   ``disco_core.geometry.mesh.load_mesh`` and checked again.

The output is deterministic for the same library versions; ``disco_core/data/PROVENANCE.md`` records
the command, the versions and the checksum of the shipped file.
"""
from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: blend radius of the smooth union (mm)
BLEND_MM = 1.6
#: padding of the marching-cubes grid around the figure's box (mm)
PAD_MM = 3.0


def ellipsoid(p, c, r):
    """Approximate signed distance to an axis-aligned ellipsoid (centre ``c``, radii ``r``) —
    Quilez's bound ``k0 (k0 - 1) / k1``; exact on the surface, which is all marching cubes needs."""
    q = (p - np.asarray(c, float)) / np.asarray(r, float)
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / np.asarray(r, float), axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def capsule(p, a, b, r):
    """Signed distance to the capsule of radius ``r`` around the segment ``a``-``b``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - r


def smin(d1, d2, k=BLEND_MM):
    """Polynomial smooth minimum (union with a fillet of about ``k`` mm)."""
    h = np.clip(0.5 + 0.5 * (d2 - d1) / k, 0.0, 1.0)
    return d2 * (1 - h) + d1 * h - k * h * (1 - h)


def figure_sdf(p):
    """The figure's signed distance (negative inside), ``p (..., 3)`` mm."""
    parts = [
        ellipsoid(p, (0.0, 0.0, 27.0), (19.0, 7.5, 7.5)),            # body
        capsule(p, (15.0, 0.0, 30.0), (23.0, 0.0, 39.0), 3.6),        # neck
        ellipsoid(p, (26.5, 0.0, 41.5), (6.0, 4.2, 4.4)),             # head
        ellipsoid(p, (32.5, 0.0, 39.5), (4.0, 2.8, 2.6)),             # snout
        ellipsoid(p, (24.0, 2.6, 47.0), (1.6, 0.8, 3.6)),             # ears: 1.6 mm thin
        ellipsoid(p, (24.0, -2.6, 47.0), (1.6, 0.8, 3.6)),
        capsule(p, (-17.5, 0.0, 30.0), (-26.0, 0.0, 25.0), 1.5),      # tail, 3 mm thick
        capsule(p, (-26.0, 0.0, 25.0), (-31.0, 0.0, 17.0), 1.4),
    ]
    for x, y in ((13.0, 4.2), (13.0, -4.2), (-13.0, 4.2), (-13.0, -4.2)):
        knee = (x + (1.5 if x > 0 else -1.5), y, 11.0)
        parts.append(capsule(p, (x, y, 24.0), knee, 2.6))             # upper leg, 5.2 mm thick
        parts.append(capsule(p, knee, (x, y, 2.2), 2.4))              # lower leg, 4.8 mm thick
        parts.append(ellipsoid(p, (x + 0.8, y, 1.4), (2.9, 2.5, 1.4)))  # hoof
    d = parts[0]
    for q in parts[1:]:
        d = smin(d, q)
    return d


def taubin(v, f, passes=6, lam=0.5, mu=-0.53):
    """Taubin smoothing with uniform weights (shrinks the mesh far less than Laplacian smoothing)."""
    import scipy.sparse as sp

    n = len(v)
    e = np.r_[f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])), (n, n)).tocsr()
    A.data[:] = 1.0
    W = sp.diags(1.0 / np.asarray(A.sum(1)).ravel()) @ A
    for _ in range(passes):
        for s in (lam, mu):
            v = v + s * (W @ v - v)
    return v


def make_figure(voxel: float = 0.3, vertices: int = 8000, noise_mm: float = 0.06, smooth: int = 6, seed: int = 1):
    """``(vertices (V, 3) float64 mm, faces (F, 3) int64)`` of the figure; ``noise_mm``: seeded
    scanner-like jitter of every vertex along its normal after smoothing."""
    import fast_simplification
    from skimage import measure

    lo, hi = np.array([-33.0, -9.0, 0.0]) - PAD_MM, np.array([37.0, 9.0, 52.0]) + PAD_MM
    axes = [np.arange(lo[k], hi[k] + voxel, voxel) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    d = figure_sdf(grid)
    # level slightly off 0 so no grid value sits exactly on the surface (no zero-area triangles)
    v, f, _, _ = measure.marching_cubes(d, level=1e-4, spacing=(voxel,) * 3, allow_degenerate=False)
    v = v + lo  # skimage winds a field that is negative inside outward already
    v, f = fast_simplification.simplify(v, f, target_reduction=1.0 - vertices / len(v))
    v = taubin(np.asarray(v, float), np.asarray(f, np.int64), passes=smooth)
    if noise_mm > 0:
        import trimesh

        n = trimesh.Trimesh(v, f, process=False).vertex_normals
        v = v + noise_mm * np.random.default_rng(seed).standard_normal(len(v))[:, None] * n
    v[:, 2] -= v[:, 2].min()
    return v, np.asarray(f, np.int64)


def check_figure(v, f) -> dict:
    """The shipped mesh's guarantees; raises ``SystemExit`` naming the one that fails."""
    import trimesh

    from disco_core.geometry.mesh import check_mesh

    check_mesh(v, f, "figure")
    tm = trimesh.Trimesh(v, f, process=False)
    euler = len(v) - len(tm.edges_unique) + len(f)
    facts = {"vertices": len(v), "faces": len(f), "watertight": bool(tm.is_watertight),
             "winding_consistent": bool(tm.is_winding_consistent), "pieces": int(len(tm.split(only_watertight=False))),
             "volume_mm3": float(tm.volume), "area_mm2": float(tm.area), "euler": int(euler),
             "extents_mm": [round(float(x), 2) for x in tm.extents]}
    bad = [k for k, ok in (("watertight", facts["watertight"]), ("winding", facts["winding_consistent"]),
                           ("one piece", facts["pieces"] == 1), ("outward", facts["volume_mm3"] > 0),
                           ("genus 0", euler == 2)) if not ok]
    if bad:
        raise SystemExit(f"figure mesh fails {bad}: {facts}")
    return facts


def write_ply(path: Path, v, f) -> None:
    """Binary little-endian PLY, float32 xyz, uchar count + int32 indices per face."""
    head = (f"ply\nformat binary_little_endian 1.0\ncomment disco figure, CC0, tools/make_figure_mesh.py\n"
            f"element vertex {len(v)}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    fr = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    fr["n"], fr["i"] = 3, f
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(head + np.asarray(v, "<f4").tobytes() + fr.tobytes())
    tmp.replace(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "disco_core" / "data" / "figure.ply"))
    ap.add_argument("--voxel", type=float, default=0.3, help="marching-cubes grid step, mm (default 0.3)")
    ap.add_argument("--vertices", type=int, default=8000, help="vertices after decimation (default 8000)")
    ap.add_argument("--noise", type=float, default=0.06, help="scanner-like noise along the normals, mm (default 0.06)")
    a = ap.parse_args(argv)
    v, f = make_figure(a.voxel, a.vertices, a.noise)
    facts = check_figure(v, f)
    out = Path(a.out)
    write_ply(out, v, f)
    from disco_core.geometry.mesh import load_mesh

    back = load_mesh(out)
    if check_figure(back.vertices, back.faces)["vertices"] != facts["vertices"]:
        raise SystemExit(f"{out} reads back with {back.n_vertices} vertices, not {facts['vertices']}")
    print(facts)
    print(f"wrote {out} ({out.stat().st_size} bytes, sha256 {hashlib.sha256(out.read_bytes()).hexdigest()})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
