"""``docs/validation.md`` and its figures from :func:`disco_core.report.validation.run_validation`.

Per scene: the table (light: full model, global term alone, homogeneous dipole, their ratio, the mean
brightness ratio model / truth, the truth's own noise floor), the closure, the spot-grid contrast, how F
was estimated and what processing cost; the product's checks on held-out Monte Carlo scenes; and a
figure per scene, one row per light: truth | model | dipole | (model - truth) / truth.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..fsutil import atomic_write_bytes
from .validation import BRIGHTNESS_TOL, CLOSURE_TOL, DIPOLE_FACTOR, GRID_TOL, SMOOTH_LIGHT, UNIFORM_LIGHT, _slug

_F = lambda v, d=3: "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{d}f}"


def _lights(m: dict) -> list[str]:
    return [k.split(".")[1] for k in m if k.startswith("relight.") and k.count(".") == 2 and k.endswith(".rel_rmse")]


def denoised(rel_rmse: float | None, noise: float | None) -> float | None:
    """The error against the noise-free truth: ``sqrt(max(rmse^2 - noise^2, 0))``. The truth's Monte Carlo
    noise is independent of the render, so ``E|m - t_noisy|^2 = |m - t|^2 + noise^2`` (both relative to the
    truth's RMS); ``None`` when either is missing."""
    if rel_rmse is None or noise is None or not np.isfinite(noise):
        return None
    return float(np.sqrt(max(float(rel_rmse) ** 2 - float(noise) ** 2, 0.0)))


def scene_table(r) -> list[str]:
    m = r.metrics
    rows = ["| light | full model | global term | dipole | full / dipole | brightness (model / truth) | truth noise "
            "| full / dipole, noise removed |",
            "|---|---|---|---|---|---|---|---|"]
    for l in _lights(m):
        full, dip = m[f"relight.{l}.rel_rmse"], m.get(f"relight.{l}.dipole.rel_rmse")
        nz = m.get(f"relight.{l}.truth_noise")
        fd, dd = denoised(full, nz), denoised(dip, nz)
        rows.append(f"| `{l}` | {_F(full)} | {_F(m.get(f'relight.{l}.global_only.rel_rmse'))} | {_F(dip)} | "
                    f"{_F(full / dip if dip else None, 2)} | {_F(m.get(f'relight.{l}.mean_ratio'))} | "
                    f"{_F(nz)} | {_F(fd / dd if (fd is not None and dd) else None, 2)} |")
    return rows


def closure_text(stats: dict) -> str:
    c = (stats or {}).get("closure") or {}
    return c.get("summary", "—")


def checks(r) -> list[tuple[str, bool, str]]:
    """The held-out checks: brightness under uniform and smooth light, full vs dipole for every light,
    closure median, spot-grid contrast."""
    m, out = r.metrics, []
    for l in (UNIFORM_LIGHT, SMOOTH_LIGHT):
        v = m.get(f"relight.{l}.mean_ratio")
        if v is not None:
            out.append((f"brightness under `{l}` within ±{BRIGHTNESS_TOL:.0%}", abs(v - 1) <= BRIGHTNESS_TOL, f"{v:.3f}"))
    for l in _lights(m):
        full, dip = m[f"relight.{l}.rel_rmse"], m.get(f"relight.{l}.dipole.rel_rmse")
        if not dip:
            continue
        nz = m.get(f"relight.{l}.truth_noise")
        fd, dd = denoised(full, nz), denoised(dip, nz)
        if fd is not None and dd:  # a noisy (Monte Carlo) truth: judged without its noise, both shown
            out.append((f"`{l}`: full model <= {DIPOLE_FACTOR} x dipole (truth noise {nz:.3f} removed)",
                        fd <= DIPOLE_FACTOR * dd, f"{fd:.3f} vs {dd:.3f} ({fd / dd:.2f}x; with the noise "
                                                  f"{full:.3f} vs {dip:.3f}, {full / dip:.2f}x)"))
        else:
            out.append((f"`{l}`: full model <= {DIPOLE_FACTOR} x dipole", full <= DIPOLE_FACTOR * dip,
                        f"{full:.3f} vs {dip:.3f} ({full / dip:.2f}x)"))
    ratio = ((r.stats.get("closure") or {}).get("ratio") or {})
    med = [ratio[c]["median"] for c in "rgb" if isinstance(ratio.get(c), dict) and ratio[c].get("median") is not None]
    if med:
        ok = all(abs(float(x) - 1) <= CLOSURE_TOL for x in med)
        out.append((f"closure median within ±{CLOSURE_TOL:.0%}", ok, " / ".join(f"{float(x):.3f}" for x in med)))
    g = m.get("spot_grid_contrast")
    if g is not None and np.isfinite(g):
        out.append((f"spot-grid contrast within ±{GRID_TOL:.0%}", abs(g) <= GRID_TOL, f"{g:+.3f}"))
    return out


def scene_figure(path: Path, eval_dir: Path, lights: list[str], title: str) -> Path | None:
    """One row per light: truth | model | dipole | relative error of the model (PNG)."""
    from ..capture.exr import read_rgb
    from ..render.image import exposure_for, tonemap
    from .figures import _plt, save_figure

    rows = []
    for l in lights:
        try:
            t = np.asarray(read_rgb(eval_dir / f"truth_{l}.exr"), float)
            mo = np.asarray(read_rgb(eval_dir / f"model_{l}.exr"), float)
        except Exception:  # a light without images (skipped): no row
            continue
        dp = eval_dir / f"dipole_{l}.exr"
        d = np.asarray(read_rgb(dp), float) if dp.is_file() else np.zeros_like(t)
        rows.append((l, t, mo, d))
    if not rows:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(rows), 4, figsize=(8.8, 2.3 * len(rows)), squeeze=False)
    for i, (l, t, mo, d) in enumerate(rows):
        mask = t.sum(axis=2) > 0
        ex = exposure_for(t, mask)
        for j, (img, name) in enumerate(((t, "truth"), (mo, "model"), (d, "dipole"))):
            axes[i, j].imshow(tonemap(img, mask, ex)[0])
            axes[i, j].set_title(f"{l}: {name}" if j == 0 else name, fontsize=8)
        err = np.where(mask, (mo.sum(2) - t.sum(2)) / np.maximum(t.sum(2), 1e-30), np.nan)
        im = axes[i, 3].imshow(err, cmap="RdBu_r", vmin=-0.5, vmax=0.5)
        axes[i, 3].set_title("(model - truth) / truth", fontsize=8)
        for a in axes[i]:
            a.set_xticks([])
            a.set_yticks([])
    fig.colorbar(im, ax=axes[:, 3].tolist(), shrink=0.6)
    fig.suptitle(title, fontsize=9)
    return save_figure(fig, path)


def write_report(results, docs: Path, out: Path, sweep: bool = False) -> Path:
    docs = Path(docs)
    (docs / "figures").mkdir(parents=True, exist_ok=True)
    lines = ["# Validation", "",
             "Written by `disco bench validation` (`make validate`; module `disco_core/report/validation.py`). "
             "Each scene is a realistic capture — a scanned mesh with its own tessellation, cameras and projector "
             "from `disco calibrate` on the virtual rig, η 3 % off, laser spots 2–3 scan edges apart, spots the "
             "cameras do not see — processed with the default options of `disco process`, then scored against its "
             "truth under held-out lights from a held-out camera. Defaults are chosen on the **tuning** scenes "
             "only; the **held-out** scenes (and the demo, `make demo`) are only reported. Relative RMSE over the "
             "pixels every render covers; *brightness* is the mean model / truth; *truth noise* the truth's own "
             "noise floor (Monte Carlo: RMS of its standard error over RMS of the truth; the diffusion truth is a "
             "quadrature, ~0.5 %). The Monte Carlo truth's noise adds to every render's error in quadrature, so "
             "the last column compares model and dipole with it removed (sqrt(rmse² − noise²)); the checks use "
             "that ratio and show both. The spot-grid contrast is defined in the module's docstring. On the Monte "
             "Carlo scenes the light of F's columns is checked at its source too: at 40 vertices of the truth mesh a "
             "pencil beam of the truth engine gives the column's total diffuse reflectance "
             "(`simulate/montecarlo/column_light.py`), against the total of the model's column at the nearest "
             "vertex — under a broad light every column counts by its total.", ""]
    for r in results if not sweep else [x for x in results if x.label == "default"]:
        g = (r.stats.get("global") or {})
        tr = g.get("transport") or {}
        pr = g.get("prior") or {}
        lines += [f"## `{r.name}` ({r.split}, {r.truth} truth)", ""] + scene_table(r) + [""]
        lines.append(f"- closure: {closure_text(r.stats)}")
        sg = r.metrics.get("spot_grid_contrast")
        lines.append(f"- spot-grid contrast under `{UNIFORM_LIGHT}`: {_F(sg)}")
        cl = r.metrics.get("columns.light_ratio_median")
        if cl:
            lo, hi = r.metrics.get("columns.light_ratio_iqr", [[None] * 3, [None] * 3])
            lines.append(f"- light of F's columns (total diffuse reflectance) over the Monte Carlo truth's, at "
                         f"{r.metrics.get('columns.points')} vertices: median {' / '.join(_F(x, 3) for x in cl)} "
                         f"(IQR {', '.join(f'{_F(a, 2)}-{_F(b, 2)}' for a, b in zip(lo, hi))}; the truth's totals "
                         f"{' / '.join(_F(x, 3) for x in r.metrics.get('columns.truth_total_median', []))})")
        if tr:
            lines.append(f"- F: {g.get('summary', '')}; spot spacing {_F(tr.get('spot_spacing_mm'), 2)} mm, scan "
                         f"{tr.get('mesh_vertices')} vertices (median edge {_F(tr.get('mesh_median_edge_mm'), 2)} mm)")
        if pr:
            prof = [p.get("log_rms") for p in pr.get("profile", [])]
            lines.append(f"- prior fit ({pr.get('objective', 'log')}): log-residual RMS of the samples "
                         f"{' / '.join(_F(x, 2) for x in pr.get('log_rms', []))}"
                         + (f", of the radial profile (light-weighted) {' / '.join(_F(x, 3) for x in prof)}" if prof else "")
                         + f", diffusion length {' / '.join(_F(x, 2) for x in pr.get('diffusion_length_mm', []))} mm"
                         + (f"; warnings: {'; '.join(pr['warnings'])}" if pr.get("warnings") else ""))
        lines.append(f"- processing {r.process['seconds']:.0f} s, peak memory {_F(r.process['peak_mb'], 0)} MB; "
                     f"simulation {r.simulate['seconds']:.0f} s")
        if r.split == "held-out" and r.truth == "montecarlo":
            lines += ["", "Checks (held-out Monte Carlo scene):", ""]
            lines += [f"- {'PASS' if ok else 'FAIL'} — {what}: {val}" for what, ok, val in checks(r)]
        fig = scene_figure(docs / "figures" / f"validation_{r.name}.png", out / r.name / f"{_slug(r.label)}.eval",
                           _lights(r.metrics), f"{r.name} ({r.truth} truth): held-out camera")
        if fig is not None:
            lines += ["", f"![{r.name}](figures/{fig.name})"]
        lines.append("")
    if sweep:
        lines += ["## How the defaults were chosen (tuning scenes only)", "",
                  "| scene | variant | mean rel. RMSE | worst full / dipole | brightness range | processing s |",
                  "|---|---|---|---|---|---|"]
        for r in results:
            ls = _lights(r.metrics)
            full = [r.metrics[f"relight.{l}.rel_rmse"] for l in ls]
            ratio = [r.metrics[f"relight.{l}.rel_rmse"] / r.metrics[f"relight.{l}.dipole.rel_rmse"] for l in ls
                     if r.metrics.get(f"relight.{l}.dipole.rel_rmse")]
            br = [r.metrics.get(f"relight.{l}.mean_ratio", np.nan) for l in ls]
            lines.append(f"| `{r.name}` | {r.label} | {np.mean(full):.4f} | {max(ratio) if ratio else float('nan'):.2f} | "
                         f"{np.nanmin(br):.3f}–{np.nanmax(br):.3f} | {r.process['seconds']:.0f} |")
        lines.append("")
    path = docs / ("validation.md" if not sweep else "tuning-sweep.md")  # tuning.md is written by hand from it
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())
    return path


__all__ = ["write_report", "scene_table", "checks", "scene_figure", "denoised"]
