"""Resampling on a Dask LocalCluster (loopback, two worker processes) gives the local run's model."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("distributed")

from conftest import simulate_pebble  # noqa: E402
from disco_core.capture.dataset import CaptureDataset  # noqa: E402
from disco_core.cli import main  # noqa: E402
from disco_core.errors import DiscoError
from disco_core.model.bundle import load_bundle
from disco_core.process.distributed import connect, partition_views
from disco_core.process.global_term import GlobalOptions
from disco_core.process.pipeline import ProcessOptions, process_capture
from disco_core.process.resample import resample_capture
from disco_core.process.spot_samples import SpotSamples


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return simulate_pebble(tmp_path_factory.mktemp("dist"))


@pytest.fixture(scope="module")
def cluster():
    with connect(workers=2) as c:
        yield c


def test_views_are_partitioned_contiguously_by_frames(capture):
    ds = CaptureDataset(capture)
    for parts in (1, 2, 4, 6, 50):
        groups = partition_views(ds, parts)
        assert sum(groups, []) == list(range(len(ds.views)))  # every view once, in order
        assert len(groups) == min(parts, len(ds.views))


def test_cluster_resampling_equals_local(capture, cluster):
    ds = CaptureDataset(capture)
    s_local, s_dist = SpotSamples(), SpotSamples()
    a = resample_capture(ds, sink=s_local)
    b = resample_capture(ds, sink=s_dist, engine=cluster)
    st = cluster.stats
    assert st["workers"] == 2 and st["tasks"] == 4 and st["bytes_sent_by_workers"] > 0
    # per-view lists, samples and spots are concatenated in view order: bit-identical
    assert np.array_equal(a.weight, b.weight) and np.array_equal(a.observed, b.observed)
    assert np.array_equal(a.censored, b.censored) and np.array_equal(a.lit, b.lit)
    assert np.array_equal(a.row_confidence, b.row_confidence)
    for k in a.spots:
        assert np.array_equal(a.spots[k], b.spots[k]), k
    assert len(s_local.blocks) == len(s_dist.blocks) > 0
    for x, y in zip(s_local.blocks, s_dist.blocks):
        assert (x.view, x.color) == (y.view, y.color)
        assert np.array_equal(x.spots, y.spots) and np.array_equal(x.values, y.values)
    # the float32 numerators are summed in another order: F within float rounding
    pos = a.F > 0
    assert pos.sum() > 1000
    assert np.max(np.abs(a.F[pos] - b.F[pos]) / a.F[pos]) < 1e-5
    assert np.array_equal(a.F > 0, b.F > 0)
    assert a.stats["frames_accepted"] == b.stats["frames_accepted"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("estimator", ["residual", "paper"])
def test_cluster_processing_gives_the_local_model(capture, cluster, tmp_path, estimator):
    def run(name, cl):
        o = ProcessOptions(global_term=GlobalOptions(estimator=estimator), closure_frames=0, resume=False)
        o.local.kernel_size, o.detail = 0, False
        if cl is None:
            process_capture(capture, tmp_path / name, o)
        else:
            o.scheduler = cl.address  # an existing scheduler, as `disco process --scheduler ADDRESS`
            stats = process_capture(capture, tmp_path / name, o)
            assert stats["distributed"]["tasks"] == 4
        return load_bundle(tmp_path / name)

    m_local, m_dist = run("local.disco", None), run("dist.disco", cluster)
    F0, F1 = (np.asarray(m.F, np.float64) * m.F_scale for m in (m_local, m_dist))
    assert np.array_equal(m_local.observed, m_dist.observed)
    if estimator == "residual":  # its F is estimated from the samples, which are bit-identical
        assert np.array_equal(F0, F1)
    else:  # the splat's rounding goes through hole filling
        assert np.max(np.abs(F0 - F1)) <= 1e-4 * np.max(F0)
        assert np.median(np.abs(F0 - F1)[F0 > 0] / F0[F0 > 0]) < 1e-5


@pytest.mark.slow
def test_cli_local_workers_and_clear_errors(capture, tmp_path, capsys):
    assert main(["--quiet", "process", str(capture), "--out", str(tmp_path / "m.disco"), "--workers", "2",
                 "--kernel-size", "0", "--no-detail", "--closure-frames", "0"]) == 0
    assert "Dask workers" in capsys.readouterr().out
    assert load_bundle(tmp_path / "m.disco").mesh.n_vertices > 0
    assert main(["--quiet", "process", str(capture), "--out", str(tmp_path / "x.disco"),
                 "--scheduler", "tcp://127.0.0.1:9", "--workers", "2"]) != 0
    with pytest.raises(DiscoError, match="scheduler"):
        connect("tcp://127.0.0.1:9", timeout_s=2)
    with pytest.raises(DiscoError, match="workers"):
        connect(None, 0)
