"""``disco plan`` and ``disco acquire``: the scan plan and the acquisition runner on the command line
(paper §4, Figure 3; the library is :mod:`.plan` and :mod:`.acquire`).

    disco plan scene.toml --out plan.toml [--reference-every N]       # prints frames, time, disk
    disco acquire plan.toml --rig rig.toml --out capture/ [--resume]
    disco acquire plan.toml --simulate --out capture/ [--fault-p 0.01]  # dry run on the device simulators

Progress is a tqdm bar with frames per second and the ETA (warm-ups and moves included); faults are
printed as they happen; Ctrl-C stops safely (lasers off) and says how to resume.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path


#: the prefix of the simulators' temporary folders (ptys, sockets) of `disco acquire --simulate`
SIM_PREFIX = "disco-sim-"


def remove_stale_sim_folders(root: str | Path | None = None) -> int:
    """Remove the simulator folders of earlier runs that were killed (their ``owner.pid`` names no live
    process; a folder without one is older than this rule and removed after an hour). Returns the count."""
    import shutil
    import time

    n = 0
    for d in Path(root or tempfile.gettempdir()).glob(f"{SIM_PREFIX}*"):
        if not d.is_dir():
            continue
        try:
            pid = int((d / "owner.pid").read_text())
            alive = True
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                alive = False
            except PermissionError:  # another user's live process
                alive = True
        except (OSError, ValueError):
            alive = time.time() - d.stat().st_mtime < 3600
        if not alive:
            shutil.rmtree(d, ignore_errors=True)
            n += 1
    return n


def _fmt_s(s: float) -> str:
    s = max(0.0, float(s))
    h, r = divmod(int(round(s)), 3600)
    m, sec = divmod(r, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


def _cmd_plan(a) -> int:
    from ..simulate.scene import load_scene
    from .plan import Pacing, plan_from_scene

    pacing = Pacing(fps=a.fps) if a.fps else None
    plan = plan_from_scene(load_scene(a.scene), reference_every=a.reference_every, pacing=pacing)
    plan.write(a.out)
    est = plan.estimate()
    print(json.dumps({"plan": str(a.out), **est, "duration": _fmt_s(est["duration_s"])}, indent=2))
    return 0


class _Bar:
    """tqdm progress with frames/s and ETA on a terminal (plain lines every few seconds elsewhere); fault
    messages printed above the bar."""

    def __init__(self, quiet: bool, tty: bool | None = None):
        self.quiet, self.bar = quiet, None
        self.tty = sys.stderr.isatty() if tty is None else tty
        self.last = -1e9

    def __call__(self, p) -> None:
        if self.quiet:
            return
        if not self.tty:  # a log: a plain line every LOG_PROGRESS_S seconds and at the end
            import time

            from ..cli import LOG_PROGRESS_S

            now = time.monotonic()
            if p.done >= p.total or now - self.last >= LOG_PROGRESS_S:
                self.last = now
                print(f"acquire: {p.done}/{p.total} captures, {p.fps:.1f} frames/s, ETA {_fmt_s(p.eta_s)}, "
                      f"faults {p.faults}", file=sys.stderr, flush=True)
            return
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(total=p.total, initial=p.done - 1, desc="acquire", unit="capture", file=sys.stderr,
                            dynamic_ncols=True)
        self.bar.set_postfix_str(f"{p.fps:.1f} frames/s, ETA {_fmt_s(p.eta_s)}, faults {p.faults}", refresh=False)
        self.bar.update(p.done - self.bar.n)

    def message(self, text: str) -> None:
        if self.bar is not None:
            self.bar.write(text, file=sys.stderr)
        else:
            print(text, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _prompt(enabled: bool, bar: _Bar):
    def ask(msg: str) -> None:
        if enabled and sys.stdin is not None and sys.stdin.isatty():
            input(f"{msg} [Enter] ")
        else:
            bar.message(f"operator: {msg} (not waiting: no terminal or --no-prompt)")
    return ask


def _cmd_acquire(a) -> int:
    from .acquire import AcquireOptions, AcquirePolicy, acquire
    from .cameras import attach_simulators, detach_simulators, open_camera
    from .devices import load_rig, open_rig
    from .plan import load_plan

    plan = load_plan(a.plan)
    sims = None
    tmp = None
    if a.simulate:
        from .simulators import FaultPlan, SimulatedRig

        remove_stale_sim_folders()
        tmp = tempfile.TemporaryDirectory(prefix=SIM_PREFIX)
        (Path(tmp.name) / "owner.pid").write_text(str(os.getpid()))
        fp = (lambda s: FaultPlan(p=a.fault_p, seed=s)) if a.fault_p else (lambda s: None)
        sims = SimulatedRig(Path(tmp.name), "pty", turntable_plan=fp(a.seed), projector_plan=fp(a.seed + 1),
                            seed=a.seed, time_scale=a.sim_time_scale).start()
        attach_simulators(sims)
        cfg = sims.config()
        cfg.extra["camera"] = {"driver": "virtual"}
        if a.rig:
            cfg.extra.update({k: v for k, v in load_rig(a.rig).extra.items() if k == "acquisition"})
    elif a.rig:
        cfg = load_rig(a.rig)
    else:
        from ..errors import InputError

        raise InputError("no rig given", "disco acquire", "pass --rig rig.toml (or --simulate for a dry run)")
    bar = _Bar(a.quiet)
    try:
        camera = open_camera(cfg.extra.get("camera"), cfg, plan)
        virtual = getattr(camera, "simulated", False)
        scale = a.time_scale if a.time_scale is not None else (a.sim_time_scale if a.simulate else 1.0)
        opts = AcquireOptions(resume=a.resume, policy=AcquirePolicy.from_table(cfg.extra.get("acquisition")),
                              time_scale=scale, clock="plan" if virtual else "wall", verify_all=a.verify_all,
                              progress=bar, prompt=None if virtual else _prompt(not a.no_prompt, bar),
                              message=bar.message)
        online = None
        if a.process:
            from ..process.online import OnlineResampler

            online = OnlineResampler(a.out, a.process)
            opts.on_commit = online.committed
        acquired = False
        try:
            stats = acquire(plan, open_rig(cfg), camera, a.out, opts)
            acquired = True
        except KeyboardInterrupt:
            bar.close()
            print(f"disco acquire: interrupted; lasers off; the journal is consistent. Resume with:\n"
                  f"  disco acquire {a.plan} {'--simulate' if a.simulate else '--rig ' + str(a.rig)} --out {a.out} "
                  f"--resume" + (f" --process {a.process}" if a.process else ""), file=sys.stderr)
            return 130
        finally:
            if online is not None and not acquired:
                online.stop()  # finished views stay checkpointed for --resume --process
        bar.close()
        if sims is not None:
            stats["faults_injected"] = sims.faults_injected()
        if online is not None:
            from ..process.online import discard_frames

            pst = online.process()
            stats["process"] = {"bundle": str(a.process), **pst.get("online", {}),
                                "stages_s": {k: round(v, 2) for k, v in pst["stages"].items()}}
            if not a.keep_frames:
                stats["process"]["frames_discarded"] = discard_frames(a.out)
        print(json.dumps(stats, indent=2, default=str))
        return 0
    finally:
        bar.close()
        if sims is not None:
            detach_simulators(sims)
            sims.stop()
        if tmp is not None:
            tmp.cleanup()


def add_parsers(sub) -> None:
    """Register ``plan`` and ``acquire`` on the ``disco`` sub-parsers."""
    s = sub.add_parser("plan", help="scene.toml -> scan plan (views, laser grid, pacing); prints frames, time, disk")
    s.add_argument("scene")
    s.add_argument("--out", required=True, help="plan TOML to write (its mesh is written beside it)")
    s.add_argument("--reference-every", type=int, default=0,
                   help="a reference-spot frame every N laser frames per colour (drift monitoring; 0 = off)")
    s.add_argument("--fps", type=float, help="laser frames per second (default 15, the paper's)")
    s.set_defaults(func=_cmd_plan)

    s = sub.add_parser("acquire", help="run a scan plan on the rig -> capture dataset (resumable)")
    s.add_argument("plan")
    s.add_argument("--rig", help="rig.toml: devices, [camera], [acquisition] policy")
    s.add_argument("--out", required=True, help="capture folder (new, or the one to --resume)")
    s.add_argument("--resume", action="store_true", help="continue an interrupted acquisition of this plan")
    s.add_argument("--verify-all", action="store_true", help="on resume, check the CRC of every committed file")
    s.add_argument("--no-prompt", action="store_true", help="never wait for the operator (camera moves, spotlights)")
    s.add_argument("--time-scale", type=float, help="multiply the plan's waits (pacing, warm-up) by this")
    s.add_argument("--process", metavar="BUNDLE",
                   help="resample every frame as it is committed and write the model BUNDLE when the scan ends "
                        "(resumable with --resume; the defaults of `disco process`)")
    s.add_argument("--keep-frames", action="store_true",
                   help="with --process: keep the raw laser frames (default: deleted once the model is written)")
    s.add_argument("--simulate", action="store_true",
                   help="dry run: start the device simulators and the virtual camera (the plan's scene)")
    s.add_argument("--sim-time-scale", type=float, default=0.01, help="--simulate: simulated device time scale")
    s.add_argument("--fault-p", type=float, default=0.0, help="--simulate: random fault probability per request")
    s.add_argument("--seed", type=int, default=0, help="--simulate: seed of the simulators and faults")
    s.set_defaults(func=_cmd_acquire)


__all__ = ["add_parsers"]
