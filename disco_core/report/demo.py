"""``disco demo``: simulate -> process -> evaluate on the shipped scene, then a report.

Writes ``DIR/capture/`` (+ ``DIR/capture.truth/``), ``DIR/<name>.disco/``, ``DIR/eval/`` and
``DIR/report.json`` / ``DIR/report.md``. ``report.json`` holds ``stages`` (seconds per stage), the
``F.*`` scores against ground truth and ``relight.<light>.*`` for every held-out light.
"""
from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Callable

from ..fsutil import atomic_write_bytes, atomic_write_json

#: texels per side of the demo model's atlas (see run_demo)
DEMO_ATLAS_SIZE = 256
#: ... and its kernel width in texels
DEMO_KERNEL_SIZE = 7


def run_demo(out: Path, scene_path: Path | None = None, progress: Callable[[str, int, int], None] | None = None,
             keep_capture: bool = True) -> dict:
    from ..process.local_term import LocalOptions
    from ..process.pipeline import ProcessOptions, process_capture
    from ..render.evaluate import evaluate
    from ..simulate.rig import simulate_capture
    from ..simulate.scene import default_scene_path, load_scene

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scene_path = Path(scene_path) if scene_path else default_scene_path()
    scene = load_scene(scene_path)
    capture = out / "capture"
    bundle = out / f"{scene.name}.disco"
    for p in (capture, Path(str(capture) + ".truth"), bundle):
        shutil.rmtree(p, ignore_errors=True)

    stages: dict[str, float] = {}
    t0 = time.perf_counter()
    t = time.perf_counter()
    sim = simulate_capture(scene, capture, progress=(lambda i, n: progress("simulate", i, n)) if progress else None)
    stages["simulate"] = time.perf_counter() - t
    t = time.perf_counter()
    # the demo's 160x128 cameras see ~0.7 mm per pixel: a 256^2 atlas (0.53 mm texels) matches them, a
    # 512^2 one (the paper's and `disco process`'s default) triples the local pass; the 7x7 kernels (the
    # paper's size) of 0.53 mm texels reach 2 mm from the entry point (measured: docs/local-term.md)
    opts = ProcessOptions(atlas_size=DEMO_ATLAS_SIZE, local=LocalOptions(kernel_size=DEMO_KERNEL_SIZE))
    proc = process_capture(capture, bundle, opts, progress=progress)
    stages["process"] = time.perf_counter() - t
    t = time.perf_counter()
    metrics = evaluate(bundle, scene, out / "eval")
    stages["evaluate"] = time.perf_counter() - t
    t = time.perf_counter()
    from .figures_sim import write_capture_figures

    write_capture_figures(capture, out / "capture_figures")
    _terms_figures(bundle, scene, out / "eval")
    stages["figures"] = time.perf_counter() - t
    stages["total"] = time.perf_counter() - t0

    report = {
        "scene": scene.name,
        "stages": stages,
        "process_stages": proc.get("stages", {}),
        "simulate": sim,
        **{k: v for k, v in metrics.items() if isinstance(v, (int, float, str))},
    }
    atomic_write_json(out / "report.json", report)
    atomic_write_bytes(out / "report.md", _markdown(report, scene, out / "eval").encode())
    return report


def _markdown(report: dict, scene, eval_dir: Path) -> str:
    lines = [f"# disco demo — scene `{report['scene']}`", "", scene.notes.strip(), "",
             "## Stages (seconds)", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in report["stages"].items()]
    lines += ["", "## Global term against ground truth", "", "| metric | value |", "|---|---|"]
    lines += [f"| {k} | {v:.4g} |" for k, v in sorted(report.items()) if k.startswith("F.") and isinstance(v, float)]
    lines += ["", "## Relighting under held-out lights and camera", "",
              "Relative RMSE against the ground truth (lower is better): the full model (local + global term "
              "with T_rho), its global term alone, and the best homogeneous dipole fitted to the measured F.", "",
              "| light | full model | PSNR (dB) | global term only | homogeneous dipole |", "|---|---|---|---|---|"]
    for l in scene.eval_lights:
        r = report.get(f"relight.{l.name}.rel_rmse")
        p = report.get(f"relight.{l.name}.psnr_db")
        g = report.get(f"relight.{l.name}.global_only.rel_rmse")
        d = report.get(f"relight.{l.name}.dipole.rel_rmse")
        if r is not None:
            cell = lambda v: "—" if v is None else f"{v:.4f} ({v / max(r, 1e-30):.2f}x)"
            lines.append(f"| {l.name} | {r:.4f} | {p:.1f} | {cell(g)} | {cell(d)} |")
    if "dipole.sigma_a.r" in report:
        fmt = lambda name: "(" + ", ".join(f"{report[f'dipole.{name}.{c}']:.4g}" for c in "rgb") + ")"
        lines += ["", f"Fitted homogeneous dipole (R, G, B): sigma_a = {fmt('sigma_a')} /mm, "
                      f"sigma_s' = {fmt('sigma_s_prime')} /mm, diffusion length {fmt('diffusion_length_mm')} mm."]
    lines += _closure_markdown(report)
    for title, folder in (("Capture", eval_dir.parent / "capture_figures"), ("Evaluation", eval_dir)):
        figs = sorted(folder.glob("*.png"))
        if figs:
            lines += ["", f"## {title} figures", ""]
            lines += [f"![{f.stem}]({folder.name}/{f.name})" for f in figs]
    return "\n".join(lines) + "\n"


def _closure_markdown(report: dict) -> list[str]:
    """The model's closure (its own accepted frames re-rendered, no truth; ``closure.*`` keys): a table of
    the ratio model / measured per colour, overall and per distance band, with the frame noise."""
    if "closure.summary" not in report:
        return []
    bands = [k[len("closure.bands."):-len(".r.median")] for k in report
             if k.startswith("closure.bands.") and k.endswith(".r.median")]
    fmt = lambda k: "—" if report.get(k) is None else f"{report[k]:.3f}"
    lines = ["", "## Closure: the model re-renders its own laser frames", "", report["closure.summary"], "",
             "| colour | model / measured (median) | IQR | 5-95 % | global term alone | "
             + " | ".join(f"{b} mm" for b in bands) + " | frame noise (1 sigma) |",
             "|---|---|---|---|---|" + "---|" * len(bands) + "---|"]
    for c in "rgb":
        p = f"closure.ratio.{c}"
        rng = f"{fmt(p + '.p05')}–{fmt(p + '.p95')}"
        cells = [fmt(f"closure.bands.{b}.{c}.median") for b in bands]
        noise = report.get(f"closure.noise.sigma.{c}")
        glob = fmt(f"closure.ratio_global.{c}.median")
        lines.append(f"| {c} | {fmt(p + '.median')} | {fmt(p + '.iqr')} | {rng} | {glob} | " + " | ".join(cells)
                     + f" | {'—' if noise is None else f'{noise:.2g}'} |")
    return lines


def _terms_figures(bundle: Path, scene, eval_dir: Path) -> list[Path]:
    """The paper's Figures 10-11 (local / global / combined / truth) for every projector light."""
    from ..capture.exr import read_rgb
    from ..model.bundle import load_bundle
    from ..render.image import camera_from_spec
    from ..render.relight import has_local_term
    from .figures import figure_terms

    model = load_bundle(bundle)
    if not has_local_term(model):
        return []
    paths = []
    for l in scene.eval_lights:
        if l.type != "projector":
            continue
        cam = camera_from_spec(scene.camera_for(l.name) or scene.eval_camera)
        truth_path = eval_dir / f"truth_{l.name}.exr"
        truth = read_rgb(truth_path) if truth_path.is_file() else None
        paths.append(figure_terms(eval_dir / f"terms_{l.name}.png", model, l, cam, truth, scene.has("fresnel"),
                                  title=f"{scene.name}: light '{l.name}' — the terms of the hierarchical model"))
    return paths
