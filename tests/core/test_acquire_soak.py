"""The soak test: a complete simulated scan through pyserial over ptys against the
device simulators, 20 runs with device faults and host crashes at random points, each resumed until
complete — every resumed dataset identical to a fault-free run's (disco_core.rig.soak defines what is
compared). ``make soak`` runs the long version."""
from __future__ import annotations

import json
import shutil

import pytest

from disco_core.rig.soak import compare, fingerprint, soak


def test_twenty_runs_with_faults_lose_nothing(tmp_path):
    res = soak(20, tmp_path, keep=False)
    assert res["line"] == (f"soak: 20 runs, {res['faults']} faults injected, 0 frames lost, 0 frames duplicated, "
                           "0 corrupt")
    assert res["faults"] >= 40 and res["crashes"] >= 20 and res["device_faults"] >= 20
    assert all(r.sessions >= 2 for r in res["results"])                # every run was stopped and resumed
    assert sum(r.sessions for r in res["results"]) >= 60


def test_the_comparison_sees_every_kind_of_damage(tmp_path):
    """The soak's verdict is only worth something if a damaged dataset is caught: a missing capture, a
    duplicated one, a changed frame, a stray file."""
    res = soak(0, tmp_path, keep=True)
    assert res["line"] == "soak: 0 runs, 0 faults injected, 0 frames lost, 0 frames duplicated, 0 corrupt"
    ref_dir = tmp_path / "reference"
    ref = fingerprint(ref_dir)
    assert compare(ref, ref_dir) == {"lost": 0, "duplicated": 0, "corrupt": 0}

    def variant(name, edit):
        d = tmp_path / name
        shutil.copytree(ref_dir, d)
        lines = (d / "journal.jsonl").read_text().splitlines()
        lines = edit(d, lines)
        (d / "journal.jsonl").write_text("\n".join(lines) + "\n")
        return compare(ref, d)

    frames = lambda lines: [i for i, x in enumerate(lines) if '"seq"' in x]   # noqa: E731
    assert variant("lost", lambda d, L: [x for i, x in enumerate(L) if i != frames(L)[3]])["lost"] == 1
    assert variant("dup", lambda d, L: L + [L[frames(L)[-1]]])["duplicated"] == 1

    def change(d, L):
        e = json.loads(L[frames(L)[5]])
        p = d / e["file"]
        other = d / json.loads(L[frames(L)[6]])["file"]
        p.write_bytes(other.read_bytes())                              # a valid frame, but the wrong one
        return L
    assert variant("changed", change)["corrupt"] >= 1

    def stray(d, L):
        (d / "frames" / "v000" / "r_09999.exr").write_bytes(b"stray")
        return L
    assert variant("stray", stray)["corrupt"] == 1


@pytest.mark.parametrize("runs", [1])
def test_soak_summary_line_format(tmp_path, runs, capsys):
    from disco_core.rig.soak import main

    assert main(["--runs", str(runs), "--angles", "0", "180", "--lasers", "4", "--quiet"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    import re
    assert re.fullmatch(r"soak: 1 runs, \d+ faults injected, 0 frames lost, 0 frames duplicated, 0 corrupt", out[-1])
