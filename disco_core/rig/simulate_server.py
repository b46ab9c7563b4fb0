"""``python -m disco_core.rig.simulate_server``: run the device simulators (paper §4's turntable and
projector) until Ctrl-C, and write the rig.toml that reaches them — to try ``disco acquire`` or a
terminal (``picocom``, ``screen``) without hardware.

    python -m disco_core.rig.simulate_server --dir /tmp/rig --transport pty --fault-p 0.01 --seed 3
"""
from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from .simulators import FAULT_KINDS, FaultPlan, SimulatedRig


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m disco_core.rig.simulate_server", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dir", type=Path, required=True, help="folder for the pty links and rig.toml")
    ap.add_argument("--transport", choices=("pty", "tcp"), default="pty")
    ap.add_argument("--time-scale", type=float, default=1.0, help="multiplies simulated durations (default 1: real time)")
    ap.add_argument("--fault-p", type=float, default=0.0, help="probability of a random fault per request")
    ap.add_argument("--faults", default=",".join(FAULT_KINDS), help="kinds of random faults, comma separated")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--homed", action="store_true", help="start the turntable homed (Idle) instead of in Alarm")
    args = ap.parse_args(argv)
    signal.signal(signal.SIGTERM, _interrupt)           # `kill PID` stops as cleanly as Ctrl-C
    kinds = tuple(k for k in args.faults.split(",") if k)
    plans = [FaultPlan(p=args.fault_p, kinds=kinds, seed=args.seed + i) for i in range(2)]
    rig = SimulatedRig(args.dir, args.transport, turntable_plan=plans[0], projector_plan=plans[1], seed=args.seed,
                       time_scale=args.time_scale, turntable_kw={"homed": args.homed})
    with rig:
        toml = rig.write_rig_toml(args.dir / "rig.toml")
        print(f"turntable: {rig.turntable.url}\nprojector: {rig.projector.url}\nrig: {toml}\nCtrl-C to stop",
              flush=True)
        try:
            while True:
                time.sleep(0.5)
        except KeyboardInterrupt:
            print(f"stopped; faults injected: {rig.faults_injected()}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
