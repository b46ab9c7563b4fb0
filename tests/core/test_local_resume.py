"""A run killed during the second pass (§7) resumes after its last finished view and gives the model an
uninterrupted run gives."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import simulate_pebble
from disco_core.model.bundle import load_bundle
from disco_core.process.pipeline import ProcessOptions, process_capture


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return simulate_pebble(tmp_path_factory.mktemp("localresume"))


@pytest.mark.slow
def test_a_pass_killed_after_a_view_resumes_to_the_same_model(capture, tmp_path):
    opts = ProcessOptions(closure_frames=0)
    process_capture(capture, tmp_path / "whole.disco", opts)
    seen = {"last": None}

    def kill_in_second_view(stage, i, n):
        if stage != "local":
            return None
        if seen["last"] is not None and i < seen["last"]:
            return None
        seen["last"] = i
        if (tmp_path / "cut.disco.work" / "local_partial.pkl").is_file():  # one view's sums are saved
            raise KeyboardInterrupt
        return None

    with pytest.raises(KeyboardInterrupt):
        process_capture(capture, tmp_path / "cut.disco", ProcessOptions(closure_frames=0), progress=kill_in_second_view)
    stats = process_capture(capture, tmp_path / "cut.disco", ProcessOptions(closure_frames=0))
    assert stats["local"]["views_resumed"] >= 1
    a, b = load_bundle(tmp_path / "whole.disco"), load_bundle(tmp_path / "cut.disco")
    assert np.array_equal(np.asarray(a.F), np.asarray(b.F))
    for k in ("kernel_params", "correction", "T_rho"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
