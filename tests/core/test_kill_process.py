"""kill -9 of `disco process` at random points (two here; 20 in `make fuzz`): the target holds the previous
bundle or the uninterrupted run's, never a mix, and a rerun gives the uninterrupted run's."""
from __future__ import annotations

import pytest

from disco_core.report.kill_test import run_kill_test


@pytest.mark.slow
def test_kill_nine_leaves_a_whole_bundle_and_a_rerun_finishes_it(tmp_path):
    r = run_kill_test(tmp_path, kills=2, seed=3)
    assert r["kills"] == 2 and r["mixed_or_broken"] == 0
    assert r["previous_kept"] + r["new_complete"] == 2
    assert r["reruns_equal"] == 2
