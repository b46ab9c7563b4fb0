"""The validation report's checks (docs/validation.md): thresholds applied as documented."""
import math

from disco_core.report.validation import SceneResult
from disco_core.report.validation_report import checks, denoised, scene_table


def _result(full, dip, noise, ratio=1.0, closure=(1.0, 1.0, 1.0), grid=0.0):
    m = {"spot_grid_contrast": grid}
    for l in ("uniform", "sky"):
        m[f"relight.{l}.rel_rmse"] = full
        m[f"relight.{l}.dipole.rel_rmse"] = dip
        m[f"relight.{l}.mean_ratio"] = ratio
        if noise is not None:
            m[f"relight.{l}.truth_noise"] = noise
    stats = {"closure": {"ratio": {c: {"median": v} for c, v in zip("rgb", closure)}}}
    return SceneResult("s", "held-out", "montecarlo", "default", m, {"seconds": 1, "peak_mb": 1}, {"seconds": 1}, stats)


def test_denoised_removes_the_truth_noise_in_quadrature():
    assert math.isclose(denoised(0.5, 0.3), 0.4)
    assert denoised(0.1, 0.2) == 0.0  # all of the error is the truth's noise
    assert denoised(0.1, None) is None


def test_checks_judge_the_dipole_ratio_without_the_truth_noise():
    # raw 0.25 / 0.35 = 0.71x fails; without the noise 0.15 / 0.304 = 0.49x passes
    ok = {what: passed for what, passed, _ in checks(_result(0.25, 0.35, 0.2))}
    assert all(ok.values()), ok
    # no noise figure (a diffusion truth): the raw ratio decides
    ok = {what: passed for what, passed, _ in checks(_result(0.25, 0.35, None))}
    assert not all(v for k, v in ok.items() if "dipole" in k)
    # brightness, closure and the spot grid fail outside their tolerances
    bad = checks(_result(0.1, 0.5, None, ratio=0.95, closure=(0.96, 1.0, 1.0), grid=0.05))
    failed = [what for what, passed, _ in bad if not passed]
    assert any("brightness" in w for w in failed) and any("closure" in w for w in failed)
    assert any("spot-grid" in w for w in failed)
    assert len(scene_table(_result(0.25, 0.35, 0.2))) == 4  # header, rule, two lights


def test_scene_figure_is_written_from_the_evaluation_images(tmp_path):
    """truth | model | dipole | error per light, read from real EXR files; a light without images has no row."""
    import numpy as np

    from disco_core.capture.exr import write_rgb
    from disco_core.report.validation_report import scene_figure

    rng = np.random.default_rng(0)
    t = rng.uniform(0.1, 1.0, (16, 20, 3)).astype(np.float32)
    t[:3] = 0.0  # background
    for name, img in (("truth", t), ("model", 1.1 * t), ("dipole", 0.9 * t)):
        write_rgb(tmp_path / f"{name}_uniform.exr", img, storage="float")
    out = scene_figure(tmp_path / "fig.png", tmp_path, ["uniform", "missing"], "test")
    assert out is not None and out.is_file() and out.stat().st_size > 1000
    assert scene_figure(tmp_path / "none.png", tmp_path, ["missing"], "test") is None


def test_report_is_written_again_from_the_results(tmp_path):
    """``--report-only``: validation.md from OUT/validation.json (no run); a sweep goes to its own page,
    never over the hand-written tuning.md; a folder without results is a clear error."""
    import json

    import pytest

    from disco_core.errors import InputError
    from disco_core.report.validation import report_from_results

    out, docs = tmp_path / "out", tmp_path / "docs"
    out.mkdir()
    with pytest.raises(InputError, match="validation results"):
        report_from_results(out, docs)
    (out / "validation.json").write_text(json.dumps([_result(0.1, 0.3, 0.02).__dict__]))
    path = report_from_results(out, docs)
    assert path.name == "validation.md" and "PASS" in path.read_text()
    (docs / "tuning.md").write_text("by hand")
    assert report_from_results(out, docs, sweep=True).name == "tuning-sweep.md"
    assert (docs / "tuning.md").read_text() == "by hand"


def test_a_capture_of_an_older_truth_engine_is_simulated_again(tmp_path, monkeypatch):
    """A cached Monte Carlo capture without the current engine version is simulated again; a diffusion one and
    a current one are kept."""
    import json

    import disco_core.report.validation as v
    from disco_core.simulate.montecarlo.constants import ENGINE_VERSION

    runs = []

    def fake_run(args, log):
        runs.append(args[1])
        out = __import__("pathlib").Path(args[3])
        out.mkdir(parents=True, exist_ok=True)
        (out / "manifest.json").write_text("{}")
        return {"seconds": 1.0, "peak_mb": 1.0}

    monkeypatch.setattr(v, "_run", fake_run)
    scenes = {s["name"]: s for s in v.scene_index()}
    for name, engine, expect_run in (("tune_figure_mc", None, True), ("tune_figure_mc", ENGINE_VERSION, False),
                                     ("tune_cow", None, False)):
        folder = tmp_path / f"{name}_{engine}"
        (folder / "capture").mkdir(parents=True)
        (folder / "capture" / "manifest.json").write_text("{}")
        done = {"seconds": 5.0, "peak_mb": 2.0} | ({} if engine is None else {"engine": engine})
        (folder / "capture.done.json").write_text(json.dumps(done))
        runs.clear()
        info = v.simulate_cached(scenes[name], folder, None)
        assert bool(runs) == expect_run, (name, engine)
        if expect_run:
            assert json.loads((folder / "capture.done.json").read_text())["engine"] == ENGINE_VERSION
            assert info["engine"] == ENGINE_VERSION


def test_a_child_run_stops_when_its_bench_is_killed():
    """The bench runs each `disco` step in a child process; killing the bench must not leave a simulation
    running on for hours (the child watches its parent)."""
    import os
    import subprocess
    import sys
    import time

    from disco_core.report import validation

    child_code = validation._CHILD.replace("from disco_core.cli import main\nrc = main(sys.argv[1:])\n",
                                           "time.sleep(60)\nrc = 0\n")
    assert child_code != validation._CHILD
    bench = subprocess.Popen([sys.executable, "-c", "import subprocess, sys, time\n"
                              f"c = subprocess.Popen([sys.executable, '-c', {child_code!r}])\n"
                              "print(c.pid, flush=True)\ntime.sleep(60)"], stdout=subprocess.PIPE, text=True)
    with bench.stdout:
        child = int(bench.stdout.readline())
    time.sleep(1.0)  # the child has started watching
    bench.kill()
    bench.wait()

    def running() -> bool:
        try:
            with open(f"/proc/{child}/stat") as f:
                return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has stopped
        except OSError:
            return False

    for _ in range(50):
        if not running():
            break
        time.sleep(0.1)
    else:
        os.kill(child, 9)
        raise AssertionError("the child ran on after its parent was killed")
