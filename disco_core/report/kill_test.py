"""Kill -9 of ``disco process`` at random points: every result is the previous bundle or the uninterrupted
run's, and a rerun finishes to the uninterrupted run's (crash-safe bundles, checkpoints; docs/reliability.md).

``python -m disco_core.report.kill_test --kills 20 --out DIR`` (``make fuzz``):

1. simulate the test pebble (``tests/data/pebble_scene.toml``, made here) once;
2. process it without interruption (the reference R) and time it;
3. for each kill: put a *previous* bundle at the target (the same capture stored as float16: another
   F.npy and model.json), start ``disco process`` into the target, ``SIGKILL`` it after a random time in
   [0, 1.1 x the reference time], and check what the target holds: the previous bundle (every F entry
   equal) or R (equal); then rerun ``disco process`` (resuming from the work folder) and check it
   equals R.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

#: the processing options of the test (closure off: it re-renders frames for minutes and writes no model;
#: the shape prior on its coarsest grid: every stage still runs and checkpoints; the grid's accuracy is not
#: what this test checks)
PROCESS_ARGS = ["--closure-frames", "0", "--shape-prior-voxels", "5000"]


def _process(capture: Path, out: Path, extra=()) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "disco_core", "--quiet", "process", str(capture), "--out", str(out),
                             *PROCESS_ARGS, *extra], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _F(path: Path) -> np.ndarray | None:
    from ..errors import DiscoError
    from ..model.bundle import load_bundle

    try:
        m = load_bundle(path)
    except DiscoError:
        return None
    return np.asarray(m.F, np.float64) * m.F_scale


def _pebble(d: Path) -> Path:
    import trimesh

    from ..cli import main

    cap = d / "capture"
    if not (d / "capture.done").is_file():
        shutil.rmtree(cap, ignore_errors=True)
        d.mkdir(parents=True, exist_ok=True)
        trimesh.creation.icosphere(subdivisions=3, radius=12.0).export(d / "pebble.ply")
        shipped = Path(__file__).resolve().parents[2] / "tests" / "data" / "pebble_scene.toml"
        if not shipped.is_file():
            raise FileNotFoundError(f"{shipped}: the kill test uses the repository's test scene")
        shutil.copy(shipped, d / "scene.toml")
        if main(["--quiet", "simulate", str(d / "scene.toml"), "--out", str(cap)]) != 0:
            raise RuntimeError("simulating the pebble failed")
        (d / "capture.done").write_text("ok")
    return cap


def run_kill_test(out: Path, kills: int = 20, seed: int = 0) -> dict:
    """The test of the module docstring; returns the counts and one row per kill."""
    out = Path(out)
    cap = _pebble(out / "pebble")
    ref_path, prev_path, target = out / "reference.disco", out / "previous.disco", out / "target.disco"
    t = time.perf_counter()
    if _process(cap, ref_path, ["--no-resume"]).wait() != 0:
        raise RuntimeError("the reference run failed")
    t_ref = time.perf_counter() - t
    if _process(cap, prev_path, ["--no-resume", "--f-dtype", "float16"]).wait() != 0:
        raise RuntimeError("the previous bundle's run failed")
    R, P = _F(ref_path), _F(prev_path)
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(int(kills)):
        shutil.rmtree(target, ignore_errors=True)
        shutil.rmtree(target.with_name(target.name + ".work"), ignore_errors=True)
        for d in out.glob(f".{target.name}.*"):
            shutil.rmtree(d, ignore_errors=True)
        shutil.copytree(prev_path, target)
        delay = float(rng.uniform(0.0, 1.1 * t_ref))
        proc = _process(cap, target)
        time.sleep(delay)
        finished = proc.poll() is not None
        if not finished:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        got = _F(target)
        held = "previous" if got is not None and np.array_equal(got, P) else \
            "new" if got is not None and np.array_equal(got, R) else "other" if got is not None else "none"
        t = time.perf_counter()
        rerun_ok = _process(cap, target).wait() == 0
        again = _F(target)
        rows.append({"kill": k, "at_s": round(delay, 2), "finished_before_kill": finished, "after_kill": held,
                     "rerun_equal": bool(rerun_ok and again is not None and np.array_equal(again, R)),
                     "rerun_s": round(time.perf_counter() - t, 1)})
    return {"reference_s": t_ref, "kills": len(rows),
            "previous_kept": sum(r["after_kill"] == "previous" for r in rows),
            "new_complete": sum(r["after_kill"] == "new" for r in rows),
            "mixed_or_broken": sum(r["after_kill"] in ("other", "none") for r in rows),
            "reruns_equal": sum(r["rerun_equal"] for r in rows), "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--out", default="fuzz_out/kill")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    r = run_kill_test(Path(a.out), a.kills, a.seed)
    print(f"kill -9 of disco process at {r['kills']} random points (reference run {r['reference_s']:.1f} s): "
          f"previous bundle kept {r['previous_kept']}, new bundle complete {r['new_complete']}, "
          f"mixed or broken {r['mixed_or_broken']}; reruns equal to the uninterrupted run {r['reruns_equal']}"
          f"/{r['kills']}")
    return 0 if r["mixed_or_broken"] == 0 and r["reruns_equal"] == r["kills"] else 1


if __name__ == "__main__":
    sys.exit(main())
