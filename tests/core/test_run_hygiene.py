"""What a run leaves behind: progress in a log is a line every few seconds (no carriage-return flood), and
the simulators' temporary folders of killed runs are removed by the next run."""
from __future__ import annotations


def test_progress_in_a_log_is_a_line_every_few_seconds(capsys):
    from disco_core.cli import _Progress
    from disco_core.rig.acquire import Progress
    from disco_core.rig.acquire_cli import _Bar

    prog = _Progress(tty=False)
    for i in range(1, 5001):
        prog("resample", i, 5000)
    lines = capsys.readouterr().err.splitlines()
    assert lines == ["resample: 1/5000 (0 %)", "resample: 5000/5000 (100 %)"]  # first and last, no \r flood
    bar = _Bar(False, tty=False)
    for i in range(1, 301):
        bar(Progress(i, 300, None, 15.0, 0.0, 0))
    err = capsys.readouterr().err
    assert "\r" not in err and len(err.splitlines()) == 2 and "300/300 captures" in err


def test_simulator_folders_of_killed_runs_are_removed(tmp_path):
    import subprocess
    import sys

    from disco_core.rig.acquire_cli import SIM_PREFIX, remove_stale_sim_folders

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    (tmp_path / f"{SIM_PREFIX}dead").mkdir()
    (tmp_path / f"{SIM_PREFIX}dead" / "owner.pid").write_text(dead)
    (tmp_path / f"{SIM_PREFIX}live").mkdir()
    (tmp_path / f"{SIM_PREFIX}live" / "owner.pid").write_text(str(__import__("os").getpid()))
    assert remove_stale_sim_folders(tmp_path) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{SIM_PREFIX}live"]


class _RunsCode:
    def __reduce__(self):
        import os

        return (os.system, ("echo this must never run",))


def test_checkpoint_states_round_trip_and_refuse_code(tmp_path):
    import pickle

    import numpy as np
    import pytest

    from disco_core.errors import InputError
    from disco_core.fsutil import load_state, save_state
    from disco_core.process.resample import ResampleState
    from disco_core.process.spot_samples import SpotSamples

    st = ResampleState(20, None, True, SpotSamples())
    st.lit[3] = True
    save_state(tmp_path / "s.pkl", {"fingerprint": "x", "state": st})
    back = load_state(tmp_path / "s.pkl")["state"]
    assert isinstance(back, ResampleState) and back.lit[3] and np.array_equal(back.glob.num, st.glob.num)
    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"fingerprint": "x", "state": _RunsCode()}))
    with pytest.raises(InputError, match="not allowed in a checkpoint"):
        load_state(tmp_path / "evil.pkl")
