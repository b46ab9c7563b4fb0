"""The ``disco`` command line: one subcommand per pipeline arrow (DESIGN.md).

    disco simulate scene.toml --out capture/
    disco process capture/ --out cow.disco
    disco render cow.disco --light spot.toml --camera view.toml --out relit.exr
    disco evaluate cow.disco --scene scene.toml --out eval/
    disco demo --out DIR
    disco validate PATH [--deep]
    disco plan scene.toml --out plan.toml
    disco acquire plan.toml --rig rig.toml --out capture/ [--resume]   (or --simulate)
    disco bench {resampling,streaming,scaling,holefill,exr,relight,compact,scan} [--quick] [--figures DIR]
    disco bench accuracy [--quick] [--out DIR] [--docs docs/]
    disco calibrate {intrinsics,pose,projector,white-balance,drift} ...
    disco bench calibration [--out DIR] [--figures DIR]
    disco bench montecarlo [--quick]

Errors from ``disco_core`` (``DiscoError``) print one line naming what, where and the fix, and exit 2.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .constants import CLOSURE_FRAMES
from .errors import DiscoError, InputError


#: seconds between progress lines when stderr is not a terminal (a log file, CI, a pipeline)
LOG_PROGRESS_S = 10.0


class _Progress:
    """Progress keyed by stage name: tqdm bars on a terminal; elsewhere (a log, CI, a pipeline) one plain
    line per stage at most every :data:`LOG_PROGRESS_S` seconds and at its end; nothing when quiet."""

    def __init__(self, quiet: bool = False, tty: bool | None = None):
        self.quiet = quiet
        self.tty = sys.stderr.isatty() if tty is None else tty
        self.bars = {}
        self.last: dict[str, float] = {}

    def __call__(self, stage: str, i: int, n: int) -> None:
        if self.quiet:
            return
        if not self.tty:
            import time

            now = time.monotonic()
            if i >= n or now - self.last.get(stage, -LOG_PROGRESS_S) >= LOG_PROGRESS_S:
                self.last[stage] = now
                print(f"{stage}: {i}/{n} ({100.0 * i / max(n, 1):.0f} %)", file=sys.stderr, flush=True)
            return
        from tqdm import tqdm

        bar = self.bars.get(stage)
        if bar is None:
            bar = self.bars[stage] = tqdm(total=n, desc=stage, unit="it", leave=False, file=sys.stderr)
        bar.total = n
        bar.n = i
        bar.refresh()
        if i >= n:
            bar.close()
            self.bars.pop(stage, None)


def _cmd_simulate(a) -> int:
    from .simulate.rig import simulate_capture
    from .simulate.scene import load_scene

    scene = load_scene(a.scene)
    if a.truth_images_only:
        from .simulate.montecarlo.truth_folder import write_eval_truth

        truth = Path(a.truth) if a.truth else Path(str(a.out) + ".truth")
        if scene.truth != "montecarlo" or not scene.eval_lights:
            raise InputError("--truth-images-only renders a Monte Carlo scene's [[evaluate.lights]]", str(a.scene),
                             'use it with truth = "montecarlo" and [[evaluate.lights]] in the scene')
        if not (truth / "truth.json").is_file():
            raise InputError("no truth folder of a simulated capture", str(truth), "run `disco simulate` first")
        index = write_eval_truth(scene, truth)
        print(json.dumps({k: {"truth_noise": v["truth_noise"], "seconds": v["seconds"], "image_spp": v["image_spp"]}
                          for k, v in index["lights"].items()}, indent=2))
        return 0
    prog = _Progress(a.quiet)
    stats = simulate_capture(scene, Path(a.out), Path(a.truth) if a.truth else None,
                             progress=lambda i, n: prog("simulate", i, n), resume=a.resume)
    summary = stats.pop("realism_summary", None)  # a scene with [realism] (docs/simulation.md)
    print(json.dumps(stats, indent=2, default=str))
    if summary:
        print("\n".join(summary))
    return 0


def _local_energy_value(text: str) -> float:
    """``--local-energy``: a number >= 1."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not (1.0 <= v < float("inf")):
        raise InputError(f"--local-energy {text}", "disco process", "give off or a number >= 1 (e.g. 1.5)")
    return v


def _trust_value(text: str) -> float:
    """``--residual-trust``: a number in [0, 1]."""
    try:
        x = float(text)
    except ValueError:
        x = float("nan")
    if not (0.0 <= x <= 1.0):
        raise InputError(f"--residual-trust {text}", "disco process", "give cv or a number in [0, 1]")
    return x


def _shape_bound_value(text: str) -> float:
    """``--shape-bound``: a ratio >= 1, or inf."""
    try:
        x = float(text)
    except ValueError:
        x = float("nan")
    if not (x >= 1.0):
        raise InputError(f"--shape-bound {text}", "disco process", "give inf or a ratio >= 1 (1: the vertex pair's)")
    return x


def _cmd_process(a) -> int:
    from .process.pipeline import ProcessOptions, process_capture

    opts = ProcessOptions(f_dtype=a.f_dtype, resume=not a.no_resume, scheduler=a.scheduler, workers=a.workers)
    if a.scheduler and a.workers:
        raise InputError("--scheduler and --workers together", "disco process",
                         "give the address of a running cluster or a number of local workers, not both")
    opts.fill.solver = a.solver
    opts.fill.psi = a.psi
    if a.iterations is not None:
        opts.fill.iterations = a.iterations
    opts.resample.hit_source = a.hit_source
    opts.resample.censor = not a.no_censor
    opts.resample.sampling = a.sampling
    opts.resample.silhouette_px = int(a.silhouette_margin)
    opts.mass_correction = not a.no_mass_correction
    opts.atlas_size = a.atlas_size
    opts.atlas_strict_stretch = a.atlas_strict_stretch
    opts.local.kernel_size = a.kernel_size
    opts.local.kernel_pooling = a.kernel_pooling
    opts.local.correction_strength = a.correction_strength
    opts.detail = not a.no_detail
    if a.detail_strength is not None:
        opts.local.detail_strength = a.detail_strength
    opts.closure_frames = a.closure_frames
    opts.global_term.estimator = a.global_estimator
    opts.global_term.resolution = a.f_resolution
    if a.transfer_reach is not None:
        opts.global_term.residual.reach = a.transfer_reach
    if a.transport_edge is not None:
        opts.global_term.edge_per_spacing = a.transport_edge
    if a.exit_factor:
        opts.global_term.exit_factor = True
    opts.global_term.shape_prior = a.shape_prior != "off"
    opts.global_term.shape_prior_method = "montecarlo" if a.shape_prior == "montecarlo" else "diffusion"
    opts.global_term.shape_prior_photons = a.shape_prior_photons
    opts.global_term.shape_prior_voxels = a.shape_prior_voxels
    opts.global_term.radial_profile = a.radial_profile
    opts.global_term.prior_fit = a.prior_fit
    opts.global_term.residual.shape_bound = _shape_bound_value(a.shape_bound)
    opts.global_term.local_energy_factor = None if a.local_energy == "off" else _local_energy_value(a.local_energy)
    opts.global_term.residual_trust = None if a.residual_trust == "cv" else _trust_value(a.residual_trust)
    stats = process_capture(a.capture, a.out, opts, progress=_Progress(a.quiet))
    print(json.dumps(stats["stages"], indent=2))
    if stats.get("global", {}).get("summary"):
        print(stats["global"]["summary"])
    for w in stats.get("global", {}).get("prior", {}).get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    if stats.get("global", {}).get("energy", {}).get("warning"):
        print(f"warning: {stats['global']['energy']['warning']}", file=sys.stderr)
    if stats.get("atlas", {}).get("stretch_warning"):
        print(f"warning: {stats['atlas']['stretch_warning']}", file=sys.stderr)
    if "closure" in stats:
        print(stats["closure"]["summary"])
    if "distributed" in stats:
        d = stats["distributed"]
        print(f"resampled on {d.get('workers')} Dask workers ({d.get('scheduler')}): {d.get('tasks')} tasks, "
              f"{d.get('bytes_sent_by_workers', 0) / 1e6:.1f} MB sent by the workers")
    return 0


def _cmd_render(a) -> int:
    from .render.render_cli import render_bundle

    stats = render_bundle(a.bundle, [Path(p) for p in a.light], Path(a.camera), Path(a.out), terms=a.terms,
                          occluder_paths=[Path(p) for p in a.occluder or ()], environment=a.environment)
    print(json.dumps(stats, indent=2))
    return 0


def _cmd_evaluate(a) -> int:
    from .render.evaluate import evaluate
    from .simulate.scene import load_scene

    metrics = evaluate(a.bundle, load_scene(a.scene), Path(a.out), log=lambda s: print(s, file=sys.stderr, flush=True),
                       truth_dir=Path(a.truth) if a.truth else None)
    print(json.dumps(metrics, indent=2))
    return 0


def _cmd_demo(a) -> int:
    from .report.demo import run_demo

    report = run_demo(Path(a.out), scene_path=Path(a.scene) if a.scene else None, progress=_Progress(a.quiet))
    keys = [k for k in report if k.startswith(("F.", "relight.")) and k.endswith(("fraction", "rel_rmse", "_filled", "_observed"))]
    for k in sorted(keys):
        print(f"{k:40s} {report[k]:.4g}")
    for w in filter(None, str(report.get("dipole.warnings", "")).split(" | ")):
        print(f"dipole baseline ({report.get('dipole.mode')} fit): warning: {w}", file=sys.stderr)
    print(f"{'stages.total':40s} {report['stages']['total']:.1f} s")
    if "closure.summary" in report:
        print(report["closure.summary"])
    print(f"report: {Path(a.out) / 'report.md'}")
    return 0


def _cmd_validate(a) -> int:
    from .validate import validate_path

    print(validate_path(Path(a.path), deep=a.deep))
    return 0


def _cmd_bench(a) -> int:
    from .report.bench import run_bench

    if a.what == "accuracy":
        from .report.accuracy_bench import run_accuracy_bench, table_rows
        from .report.bench import table

        res = run_accuracy_bench(Path(a.out), quick=a.quick, docs=Path(a.docs) if a.docs else None,
                                 log=None if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True)))
        print(table(table_rows(res), "What accuracy costs in time"))
        print("\n".join(res["notes"] + [f"wrote {f}" for f in res["files"]]))
        return 0
    if a.what == "calibration":
        from .calibrate.bench_calibration import run_bench_calibration
        from .report.bench import table

        res = run_bench_calibration(Path(a.out) / "calibration", Path(a.figures) if a.figures else None,
                                    log=None if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True)))
        print(table(res["rows"], "Calibration: recovered errors against the issue's limits"))
        print("seconds: " + ", ".join(f"{k} {v}" for k, v in res["seconds"].items()))
        return 0 if all(r["result"] != "FAIL" for r in res["rows"]) else 1
    if a.what == "validation":
        from .report.validation import report_from_results, run_validation

        if a.report_only:
            if not a.docs:
                raise InputError("--report-only writes the report", "disco bench validation", "give --docs (docs/)")
            print(report_from_results(Path(a.out), Path(a.docs), sweep=a.sweep or bool(a.variants)))
            return 0
        res = run_validation(Path(a.out), a.split, a.scenes.split(",") if a.scenes else None, sweep=a.sweep or bool(a.variants),
                             variants=a.variants.split(",") if a.variants else None,
                             docs=Path(a.docs) if a.docs else None,
                             log=None if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True)))
        print(f"{len(res)} scene runs; results in {Path(a.out) / 'validation.json'}")
        return 0
    print(run_bench(a.what, Path(a.out), quick=a.quick, figures=Path(a.figures) if a.figures else None))
    if a.what == "compact" and a.models:
        from .report.bench import table
        from .report.compact_bench import MODELS_TITLE, bench_compact_models

        rows = bench_compact_models(a.models, Path(a.out),
                                    log=None if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True)))
        print(table(rows, MODELS_TITLE))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="disco", description="DISCO: acquire, process and relight translucent objects")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("simulate", help="virtual rig acquisition: scene.toml -> capture dataset")
    s.add_argument("scene")
    s.add_argument("--out", required=True)
    s.add_argument("--truth", help="ground-truth folder (default: OUT.truth, never read by `disco process`)")
    s.add_argument("--truth-images-only", action="store_true",
                   help="Monte Carlo scenes: re-render only the [[evaluate.lights]] truth images into the truth "
                        "folder of a capture simulated before (e.g. after raising [montecarlo] image_spp)")
    s.add_argument("--resume", action="store_true",
                   help="Monte Carlo scenes: continue an interrupted simulation from the parts it finished "
                        "(kept in OUT.mc-partial/); OUT and its truth folder are written again")
    s.set_defaults(func=_cmd_simulate)

    s = sub.add_parser("process", help="capture dataset -> model bundle (global term, local kernels, T_rho)")
    s.add_argument("capture")
    s.add_argument("--out", required=True)
    s.add_argument("--solver", choices=["direct", "explicit"], default="direct",
                   help="hole filling: sparse solve of the steady state (default) or the paper's iteration")
    s.add_argument("--psi", choices=["least_squares", "median"], default="least_squares")
    s.add_argument("--iterations", type=int, help="iterations of the explicit solver")
    s.add_argument("--hit-source", choices=["peak", "projector"], default="projector",
                   help="hit point from the projector ray (default; the peak then only checks it) or from the "
                        "camera's sub-pixel peak (paper)")
    s.add_argument("--sampling", choices=["hat", "bilinear"], default="hat",
                   help="R_d samples at the vertices: hat-function projection of the pixels (default; conserves "
                        "the exitant flux) or the paper's bilinear look-up at the vertex")
    s.add_argument("--silhouette-margin", type=int, default=0, metavar="PX",
                   help="hat sampling: leave out the pixels within PX pixels of the silhouette or an occluding "
                        "contour (partly covered, they read low; default 0: every object pixel)")
    s.add_argument("--no-mass-correction", action="store_true",
                   help="keep hat-sampled rows as fan averages (skip the consistent-mass step)")
    s.add_argument("--no-censor", action="store_true",
                   help="average every sample, also below the noise (paper); default: such entries are observed as 0")
    s.add_argument("--f-dtype", choices=["float32", "float16", "compact"], default="float32",
                   help="how F is stored: float32 (default), float16 (half the size) or compact (an H-matrix of "
                        "clustered low-rank blocks, 1/23-1/31 of float32 on the validation models at ~0.05%% "
                        "error in F Phi)")
    s.add_argument("--no-resume", action="store_true", help="ignore a checkpoint of an interrupted run")
    s.add_argument("--scheduler", metavar="ADDRESS",
                   help="resample on the Dask cluster at this scheduler (tcp://host:8786); every worker must see "
                        "the capture folder at the same path (docs/scaling.md)")
    s.add_argument("--workers", type=int, default=0, metavar="N",
                   help="resample on N local Dask worker processes (a LocalCluster on the loopback)")
    s.add_argument("--atlas-size", type=int, default=512, help="texels per side of the texture atlas (default 512)")
    s.add_argument("--atlas-strict-stretch", action="store_true",
                   help="fail if the atlas's texture stretch misses the bound of 2 (paper §7) even after splitting "
                        "charts; default: use the best atlas and warn")
    s.add_argument("--kernel-size", type=int, choices=[0, 5, 7, 9], default=7,
                   help="local filter kernels of this many texels (paper §7: 7); 0: no local term")
    s.add_argument("--kernel-pooling", choices=["global", "texel"], default="global",
                   help="one robust kernel shape everywhere (default) or every texel its own fit (paper §7.2)")
    s.add_argument("--correction-strength", type=float, default=0.5,
                   help="correction texture C = (measured C)^strength; 1 = the paper's C (§7.1), default 0.5")
    s.add_argument("--no-detail", action="store_true", help="no detail texture T_rho (§6.3)")
    s.add_argument("--detail-strength", type=float, default=None,
                   help="the detail texture's exponent on its measured ratio (0..1; default "
                        "LocalOptions.detail_strength, docs/processing.md)")
    s.add_argument("--global-estimator", choices=["residual", "paper"], default="residual",
                   help="global term: a fitted physical prior times the measured residual, moved from each spot "
                        "to its vertices (default) or the paper's splat onto the spot's triangle and filter "
                        "(§6.1-6.2)")
    s.add_argument("--f-resolution", choices=["auto", "mesh"], default="auto",
                   help="estimate F on a transport mesh decimated to the spot spacing (default, when the mesh "
                        "is finer) or on the capture's mesh")
    s.add_argument("--exit-factor", action="store_true",
                   help="residual estimator: a per-vertex exit factor measured on the capture's mesh (F's rows at "
                        "the mesh's resolution instead of the transport mesh's; experimental, docs/processing.md)")
    s.add_argument("--local-energy", default="1.5", metavar="{off,FACTOR}",
                   help="residual estimator: a column of F may hold at most FACTOR times the median light of the "
                        "columns within two spot spacings (default 1.5); off: only the global energy limit")
    s.add_argument("--shape-prior", choices=["on", "montecarlo", "off"], default="on",
                   help="residual estimator: the prior in the object's own shape, the dipole times a shape factor "
                        "from a diffusion solve in the scanned volume (on, default) or from photons traced through "
                        "it (montecarlo: no diffusion approximation, slower); off: the half-space dipole alone")
    s.add_argument("--shape-prior-photons", type=int, default=None, metavar="N",
                   help="residual estimator, --shape-prior montecarlo: photons per transport vertex and colour "
                        "(default 1000; the noise of the factor falls as 1/sqrt(N), the time grows as N)")
    s.add_argument("--prior-fit", choices=["energy", "log"], default="energy",
                   help="residual estimator: fit the prior to the scan's radial profile, each distance weighted "
                        "by its share of the light (energy, default), or to every sample's log alike (log, the "
                        "earlier fit: it buys the near peak with the far light; docs/processing.md)")
    s.add_argument("--radial-profile", choices=["vertex", "hat", "off"], default="vertex",
                   help="residual estimator: the prior times the scan's own radial profile over it, a factor of "
                        "the distance per colour measured from the spots, so that entries no camera saw keep the "
                        "profile's light: vertex (default) each distance bin's ratio at the vertex pair's "
                        "distance; hat: a factor of the kernel solved inside the samples' hat averages; off: the "
                        "dipole in the shape alone (docs/processing.md)")
    s.add_argument("--shape-bound", default="2", metavar="{inf,RATIO}",
                   help="residual estimator: the shape factor that divides the measured light is the spot's own, "
                        "held within RATIO of the one at the vertex pair F multiplies (default 2; inf: unbounded, "
                        "as before; 1: the vertex pair's alone; docs/processing.md)")
    s.add_argument("--shape-prior-voxels", type=int, default=20_000, metavar="N",
                   help="the shape prior's grid: about N voxels in the volume (default 20000; its time grows as "
                        "N squared, the error of the grid's steps falls: docs/processing.md)")
    s.add_argument("--residual-trust", default="1", metavar="{cv,0..1}",
                   help="residual estimator: the exponent of the measured residual over the fitted material; "
                        "1 (default): the residual as estimated; cv: chosen per colour by predicting withheld "
                        "spots (docs/processing.md); 0: the fitted homogeneous material alone")
    s.add_argument("--transport-edge", type=float, default=None,
                   help="the transport mesh's median edge in spot spacings (default 1)")
    s.add_argument("--transfer-reach", type=float, default=None,
                   help="a spot's residual reaches the vertices within this many bandwidths (half spot "
                        "spacings; default 2)")
    s.add_argument("--closure-frames", type=int, default=CLOSURE_FRAMES,
                   help=f"accepted frames the finished model re-renders and compares with (closure; default "
                        f"{CLOSURE_FRAMES}); 0: off")
    s.set_defaults(func=_cmd_process)

    s = sub.add_parser("render", help="relight a model bundle from a camera")
    s.add_argument("bundle")
    s.add_argument("--light", action="append", required=True, help="light TOML file (repeatable)")
    s.add_argument("--camera", required=True, help="camera TOML file")
    s.add_argument("--out", required=True, help="output EXR (a PNG preview is written beside it)")
    s.add_argument("--terms", default="local,global",
                   help="terms to render: local,global (default), global or local (paper §8, Figures 10-11)")
    s.add_argument("--occluder", action="append", metavar="MESH",
                   help="a mesh (PLY/OBJ/STL, mm, world frame) that casts shadows on the object (repeatable)")
    s.add_argument("--environment", default="exact", choices=("exact", "sh"),
                   help="environment lights: exact (every cell a shadowed directional light, default) or sh "
                        "(the precomputed spherical-harmonic transfer: band-limited, fast for many skies)")
    s.set_defaults(func=_cmd_render)

    s = sub.add_parser("evaluate", help="relight model and ground truth under held-out lights and camera")
    s.add_argument("bundle")
    s.add_argument("--scene", required=True)
    s.add_argument("--out", required=True)
    s.add_argument("--truth", default=None,
                   help="the capture's truth folder (CAPTURE.truth) when the scene's truth is montecarlo (its truth "
                        "images are rendered by disco simulate and read from there); default: CAPTURE.truth next to "
                        "the capture named in the bundle's provenance, when it exists")
    s.set_defaults(func=_cmd_evaluate)

    s = sub.add_parser("demo", help="simulate -> process -> evaluate on the shipped scene; writes a report")
    s.add_argument("--out", default="demo_out")
    s.add_argument("--scene", help="another scene file (default: the shipped cow)")
    s.set_defaults(func=_cmd_demo)

    s = sub.add_parser("validate", help="validate a scene, capture folder or model bundle")
    s.add_argument("path")
    s.add_argument("--deep", action="store_true",
                   help="a capture: also decode every frame (size, finite pixels); the default checks the manifest, "
                        "mesh, journal coverage and every file's checksum")
    s.set_defaults(func=_cmd_validate)

    s = sub.add_parser("bench", help="benchmarks that print tables")
    s.add_argument("what", choices=["resampling", "streaming", "scaling", "holefill", "exr", "relight", "environment",
                                    "compact",
                                    "scan", "accuracy",
                                    "calibration", "montecarlo", "validation", "all"],
                   help="accuracy: the accuracy-versus-time sweep (10-20 min; not part of 'all'); montecarlo: the "
                        "Monte Carlo truth's speed (a few minutes; not part of 'all')")
    s.add_argument("--out", default="bench_out")
    s.add_argument("--models", nargs="+", metavar="DIR",
                   help="compact: also rewrite these validation scene folders' models (DIR/default.disco) compact "
                        "and evaluate them against the truth (minutes per scene)")
    s.add_argument("--quick", action="store_true", help="holefill: fewer explicit iterations (20, 100, 400); "
                   "streaming: 10^4 frames instead of 10^5; "
                   "scan: the 8k scan only (the 20k one takes ~15 min); "
                   "accuracy: a smaller rig and mesh, one light, six points (~2 min)")
    s.add_argument("--figures", help="holefill: folder for the figures (default: --out)")
    s.add_argument("--docs", help="accuracy: also write accuracy-vs-time.md and figures/ into this folder (docs/); "
                   "validation: validation.md (tuning-sweep.md with --sweep)")
    s.add_argument("--split", choices=["tuning", "held-out", "all"], default="held-out",
                   help="validation: the scenes to run (disco_core/data/validation/index.toml)")
    s.add_argument("--scenes", help="validation: only these scenes (comma-separated names)")
    s.add_argument("--sweep", action="store_true", help="validation: the tuning sweep of processing variants")
    s.add_argument("--variants", default=None,
                   help="validation: the sweep's variants to run, comma-separated labels (implies --sweep)")
    s.add_argument("--report-only", action="store_true",
                   help="validation: write the report (--docs) again from OUT/validation.json and the evaluations "
                        "under OUT, running nothing")
    s.set_defaults(func=_cmd_bench)

    from .rig.acquire_cli import add_parsers as _rig_parsers   # disco plan, disco acquire (the real rig)

    _rig_parsers(sub)
    from .calibrate.cli import add_calibrate_parser   # disco calibrate ... (paper §4.4)

    add_calibrate_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except DiscoError as exc:
        print(f"disco {args.cmd}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"disco {args.cmd}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
