"""The soak test of the acquisition (paper §4: a scan of hours must survive the
hardware's faults).

A complete simulated scan runs through pyserial over ptys against the device simulators
(:class:`~.simulators.SimulatedRig`) with the virtual camera. Each *run* injects faults at random points:
device faults from the simulators' :class:`~.simulators.FaultPlan` (disconnect, timeout, garbled reply,
controller reset, alarm) on both devices, and crashes of the host at random captures — a kill before a
frame is grabbed, Ctrl-C with the laser on, and a kill while committing that leaves a complete but
uncommitted frame, a temporary file and a torn journal line behind. Some runs use the ``abort`` policy,
so that every device fault stops the acquisition. After each stop the acquisition is resumed until it
completes; the dataset must then be IDENTICAL to a fault-free run's:

- the committed captures (journal entries with a file) are the same, in the same order, each once;
- every committed file has the CRC of the fault-free run's file for the same capture (and its own
  journal CRC); no other file is left under ``frames/`` or ``lit/``; frame ``seq`` numbers are 0..n-1;
- the manifest is equal except its ``acquisition`` section (status, plan hash, counts).

Journal entries without a file (sessions, faults, device events) and the times ``t_s`` / ``t_wall`` are
not compared: they differ by nature. Counted: ``lost`` (captures of the fault-free run missing),
``duplicated`` (a capture committed more than once), ``corrupt`` (a file that differs, fails its CRC or
does not decode; a stray file; a wrong order or seq; a manifest that differs).

``python -m disco_core.rig.soak --runs 200`` (``make soak``) ends with the line
``soak: R runs, F faults injected, L frames lost, D frames duplicated, C corrupt``.
"""
from __future__ import annotations

import argparse
import json
import logging
import random
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..capture.dataset import frame_crc, frame_relpath, ref_relpath
from ..capture.exr import read_exr
from ..errors import FrameError
from .acquire import AcquireOptions, AcquirePolicy, AcquisitionAborted, acquire
from .journal import entry_key
from .plan import Pacing, ScanPlan, plan_from_scene

SOAK_SCENE = """# the soak test's scan: a small marble pebble, one camera, two turntable angles, tiny frames
schema_version = 1
name = "soak"
seed = 5
effects = ["fresnel", "beam_footprint", "shot_noise", "read_noise", "dynamic_range"]

[mesh]
path = "pebble.ply"

[material]
base = "marble"

[rig]
turntable_deg = {angles}
frame_storage = "float"
frame_compression = "zip"

[rig.camera]
width = {w}
height = {h}
fov_x_deg = 26.0

[[rig.cameras]]
position = [100.0, -30.0, 25.0]
target = [0.0, 0.0, 0.0]

[rig.projector]
position = [110.0, 15.0, 40.0]
target = [0.0, 0.0, 0.0]
grid_step_mm = 3.0

[rig.camera_model]
full_scale = 2.0
"""


class SimulatedCrash(BaseException):
    """The host "dies" (not an Exception: nothing in the runner may catch it)."""


def make_soak_plan(directory: str | Path, angles=(0.0, 180.0), lasers_per_view: int = 6, size=(40, 32),
                   reference_every: int = 4) -> tuple[Path, ScanPlan]:
    """Write the soak scene (and its pebble mesh) into ``directory``; return (scene path, plan) with at
    most ``lasers_per_view`` laser positions per view (spread over those that hit)."""
    import trimesh

    from ..simulate.scene import load_scene

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    trimesh.creation.icosphere(subdivisions=2, radius=12.0).export(d / "pebble.ply")
    sp = d / "soak_scene.toml"
    sp.write_text(SOAK_SCENE.format(angles=list(map(float, angles)), w=size[0], h=size[1]))
    plan = plan_from_scene(load_scene(sp), reference_every=reference_every,
                           pacing=Pacing(fps=15.0, laser_warmup_s=5.0, galvo_settle_s=0.001))
    for i, v in enumerate(plan.views):
        keep = np.unique(np.linspace(0, len(v.lasers) - 1, min(lasers_per_view, len(v.lasers))).astype(int))
        plan.views[i] = type(v)(v.index, v.camera_index, v.turntable_deg, v.lasers[keep])
    return sp, plan


# ------------------------------------------------------------------------------------------- comparison

def fingerprint(out: str | Path) -> dict:
    """What two runs must share: committed keys in order, each file's CRC, the manifest minus ``acquisition``."""
    out = Path(out)
    keys, crc, seqs = [], {}, []
    for line in (out / "journal.jsonl").read_bytes().split(b"\n"):
        if not line.strip():
            continue
        e = json.loads(line)
        k = entry_key(e)
        if k is None:
            continue
        keys.append(k)
        crc.setdefault(k, []).append((e["file"], e["crc32"]))
        if "seq" in e:
            seqs.append(e["seq"])
    man = json.loads((out / "manifest.json").read_text())
    man.pop("acquisition", None)
    return {"keys": keys, "crc": crc, "seqs": seqs, "manifest": man}


def compare(ref: dict, out: str | Path) -> dict[str, int]:
    """``{"lost", "duplicated", "corrupt"}`` of the capture in ``out`` against the fault-free fingerprint."""
    out = Path(out)
    fp = fingerprint(out)
    keys = fp["keys"]
    lost = len(set(ref["keys"]) - set(keys))
    duplicated = len(keys) - len(set(keys))
    corrupt = 0
    committed = set()
    for k, entries in fp["crc"].items():
        for rel, c in entries:
            committed.add(str(Path(rel)))
            p = out / rel
            bad = not p.is_file() or frame_crc(p) != c or k not in ref["crc"] or ref["crc"][k][0][1] != c
            if not bad:
                try:
                    read_exr(p)
                except FrameError:
                    bad = True
            corrupt += bad
    for sub in ("frames", "lit"):
        for p in (out / sub).rglob("*") if (out / sub).is_dir() else []:
            if p.is_file() and str(p.relative_to(out)) not in committed:
                corrupt += 1                                   # a stray (uncommitted or temporary) file
    uniq = list(dict.fromkeys(keys))
    if uniq != [k for k in ref["keys"] if k in set(uniq)]:
        corrupt += 1                                           # committed out of order
    if fp["seqs"] != list(range(len(fp["seqs"]))):
        corrupt += 1
    if fp["manifest"] != ref["manifest"]:
        corrupt += 1
    return {"lost": lost, "duplicated": duplicated, "corrupt": corrupt}


# ------------------------------------------------------------------------------------------- one run

@dataclass
class RunResult:
    run: int
    sessions: int
    device_faults: int
    crashes: int
    lost: int
    duplicated: int
    corrupt: int
    seconds: float

    @property
    def faults(self) -> int:
        return self.device_faults + self.crashes


class _Crasher:
    """Hook of the runner that kills the host at chosen captures (each once)."""

    def __init__(self, plan: ScanPlan, at: dict[int, str]):
        self.plan, self.at, self.done = plan, dict(at), 0

    def __call__(self, point: str, item, out: Path) -> None:
        mode = self.at.get(item.n_item)
        if mode is None or (point == "commit") != (mode == "torn"):
            return
        del self.at[item.n_item]
        self.done += 1
        if mode == "interrupt":
            raise KeyboardInterrupt
        if mode == "torn":                    # died while committing: complete file, temp file, torn line
            rel = ("lit/v%03d.exr" % item.view if item.kind == "lit" else
                   frame_relpath(item.view, item.color, item.laser) if item.kind == "frame" else
                   ref_relpath(item.view, item.color, item.n))
            p = out / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(b"\x76\x2f\x31\x01 not the frame")
            (p.parent / f".{p.stem}.crash.exr").write_bytes(b"half a file")
            with open(out / "journal.jsonl", "ab") as f:
                f.write(b'{"seq": 999, "view": 0, "color": "r", "la')
        raise SimulatedCrash(f"killed at capture {item.n_item} ({mode})")


def soak_run(run: int, plan: ScanPlan, scene, ref: dict, workdir: Path, *, p_fault: float | None = None,
             max_sessions: int = 80) -> RunResult:
    """One run: random device faults and crashes, resumed until complete, compared with ``ref``."""
    from .cameras import VirtualCamera
    from .devices import open_rig
    from .simulators import FaultPlan, SimulatedRig

    rng = random.Random(run * 7919 + 17)
    n_items = len(plan.items())
    p = rng.uniform(0.02, 0.06) if p_fault is None else p_fault
    tt_plan = FaultPlan(p=p * 3, seed=10_000 + run, max_faults=rng.randint(1, 3))
    pj_plan = FaultPlan(p=p, seed=20_000 + run, max_faults=rng.randint(2, 6))
    crashes = {rng.randrange(n_items): rng.choice(("kill", "interrupt", "torn")) for _ in range(rng.randint(1, 3))}
    policy = AcquirePolicy(reconnect_delay_s=0.02) if rng.random() < 0.6 else \
        AcquirePolicy(on_recover="abort", on_reconnect="abort", on_retry="abort", reconnect_delay_s=0.02)
    crasher = _Crasher(plan, crashes)
    out = workdir / f"run{run:04d}"
    t0 = time.monotonic()
    sessions = 0
    with SimulatedRig(workdir / f"sim{run:04d}", "pty", turntable_plan=tt_plan, projector_plan=pj_plan, seed=run,
                      time_scale=0.01, down_s=0.03) as sims:
        cfg = sims.config(projector_timeout_s=0.15, turntable_timeout_s=0.2, turntable_reset_timeout_s=1.0,
                          projector_reset_timeout_s=0.6)
        camera = VirtualCamera(scene, sims.turntable, sims.projector)
        while True:
            sessions += 1
            if sessions > max_sessions:
                raise RuntimeError(f"soak run {run}: not complete after {max_sessions} sessions")
            rig = open_rig(cfg)                                # new drivers, as a restarted program has
            opts = AcquireOptions(resume=sessions > 1, policy=policy, time_scale=0.0, clock="plan", hook=crasher)
            try:
                acquire(plan, rig, camera, out, opts)
                break
            except (AcquisitionAborted, SimulatedCrash, KeyboardInterrupt):
                continue
        device_faults = sum(sims.faults_injected().values())
        for s in (sims.turntable, sims.projector):
            if s.error is not None:
                raise RuntimeError(f"simulator thread died: {s.error!r}")
    c = compare(ref, out)
    return RunResult(run, sessions, device_faults, crasher.done, c["lost"], c["duplicated"], c["corrupt"],
                     time.monotonic() - t0)


def reference_run(plan: ScanPlan, scene, workdir: Path) -> dict:
    """The fault-free run's fingerprint."""
    from .cameras import VirtualCamera
    from .devices import open_rig
    from .simulators import SimulatedRig

    out = workdir / "reference"
    with SimulatedRig(workdir / "sim_ref", "pty", time_scale=0.01) as sims:
        acquire(plan, open_rig(sims.config()), VirtualCamera(scene, sims.turntable, sims.projector), out,
                AcquireOptions(time_scale=0.0, clock="plan"))
    return fingerprint(out)


def soak(runs: int = 20, workdir: str | Path | None = None, *, angles=(0.0, 180.0), lasers_per_view: int = 6,
         size=(40, 32), keep: bool = False, log=None) -> dict:
    """``runs`` soak runs; returns totals and the summary ``line``. ``log(text)`` gets one line per run."""
    from ..simulate.scene import load_scene

    tmp = Path(tempfile.mkdtemp(prefix="disco-soak-")) if workdir is None else Path(workdir)
    tmp.mkdir(parents=True, exist_ok=True)
    quiet = [logging.getLogger(n) for n in ("disco.acquire", "disco.rig")]
    levels = [q.level for q in quiet]
    for q in quiet:
        q.setLevel(logging.CRITICAL)                         # the faults are the point: no warnings wall
    try:
        sp, plan = make_soak_plan(tmp / "scene", angles, lasers_per_view, size)
        scene = load_scene(sp)
        ref = reference_run(plan, scene, tmp)
        results = []
        for r in range(runs):
            res = soak_run(r, plan, scene, ref, tmp)
            results.append(res)
            if log is not None:
                log(f"run {r:4d}: {res.sessions:2d} sessions, {res.device_faults} device faults, {res.crashes} "
                    f"crashes, lost {res.lost}, duplicated {res.duplicated}, corrupt {res.corrupt} "
                    f"({res.seconds:.1f} s)")
            if not keep:
                shutil.rmtree(tmp / f"run{r:04d}", ignore_errors=True)
        tot = {k: sum(getattr(x, k) for x in results) for k in ("faults", "lost", "duplicated", "corrupt",
                                                                 "sessions", "device_faults", "crashes")}
        line = (f"soak: {runs} runs, {tot['faults']} faults injected, {tot['lost']} frames lost, "
                f"{tot['duplicated']} frames duplicated, {tot['corrupt']} corrupt")
        return {**tot, "runs": runs, "captures_per_run": len(plan.items()), "results": results, "line": line}
    finally:
        for q, lv in zip(quiet, levels):
            q.setLevel(lv)
        if workdir is None and not keep:
            shutil.rmtree(tmp, ignore_errors=True)



# ------------------------------------------------------------------------------------------- figure

def soak_figure(out: str | Path, png: str | Path, title: str = "") -> Path:
    """One run at a glance: which captures (plan order, x) each session (y) committed, and where the
    faults struck (markers by kind), from the capture's journal. Written as PNG (Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries = [json.loads(x) for x in (Path(out) / "journal.jsonl").read_bytes().split(b"\n") if x.strip()]
    sessions, faults, n, s, ended = [], [], 0, -1, True
    for e in entries:
        if e.get("event") == "session":
            if not ended:                                  # the last session left no word: it was killed
                faults.append((s, n, "killed (no journal entry)", None))
            s += 1
            ended = False
            sessions.append([n, n])
        elif entry_key(e) is not None:
            n += 1
            sessions[s][1] = n
        elif e.get("event") == "fault":
            faults.append((s, e["item"], e["kind"], e.get("action")))
        elif e.get("event") in ("interrupted", "aborted"):
            faults.append((s, n, e["event"], None))
            ended = True
    fig, ax = plt.subplots(figsize=(9, 1.2 + 0.32 * max(len(sessions), 2)))
    for i, (a, b) in enumerate(sessions):
        ax.barh(i, max(b - a, 0.3), left=a, height=0.6, color="#8fb3d9", edgecolor="#335")
    style = {"DeviceReset": ("o", "#c33"), "DeviceAlarm": ("s", "#c80"), "PositionError": ("^", "#a3a"),
             "DeviceTimeout": ("v", "#555"), "DeviceDisconnected": ("D", "#333"), "interrupted": ("X", "k"),
             "aborted": ("P", "#c33"), "killed (no journal entry)": ("x", "k")}
    seen = set()
    for si, item, kind, _ in faults:
        m, c = style.get(kind, ("*", "#383"))
        ax.plot([item], [si], m, color=c, ms=7, label=None if kind in seen else kind)
        seen.add(kind)
    ax.set_xlabel("capture (plan order)")
    ax.set_ylabel("session")
    ax.set_yticks(range(len(sessions)))
    ax.invert_yaxis()
    ax.set_title(title or "one soak run: what each session committed, and the faults", fontsize=10)
    if seen:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m disco_core.rig.soak", description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--angles", type=float, nargs="+", default=[0.0, 120.0, 240.0])
    ap.add_argument("--lasers", type=int, default=8, help="laser positions per view")
    ap.add_argument("--workdir", help="keep the runs here (default: a temporary folder, removed)")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--figure", help="write a PNG of the first run's sessions and faults here")
    a = ap.parse_args(argv)
    t0 = time.monotonic()
    workdir = a.workdir or (tempfile.mkdtemp(prefix="disco-soak-") if a.figure else None)
    res = soak(a.runs, workdir, angles=a.angles, lasers_per_view=a.lasers, keep=workdir is not None,
               log=None if a.quiet else (lambda s: print(s, file=sys.stderr, flush=True)))
    if a.figure and a.runs:
        soak_figure(Path(workdir) / "run0000", a.figure)
    if workdir is not None and a.workdir is None:
        shutil.rmtree(workdir, ignore_errors=True)
    print(f"{res['captures_per_run']} captures per run, {res['sessions']} sessions, {res['device_faults']} device "
          f"faults, {res['crashes']} crashes, {time.monotonic() - t0:.0f} s", file=sys.stderr)
    print(res["line"])
    bad = res["lost"] + res["duplicated"] + res["corrupt"]
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
