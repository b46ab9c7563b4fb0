import json

import numpy as np
import pytest

from disco_core.errors import SchemaError
from disco_core.model.bundle import Model, load_bundle, write_bundle


def _model(mesh, peak=5.0):
    n = mesh.n_vertices
    rng = np.random.default_rng(0)
    d = np.linalg.norm(mesh.vertices[:, None] - mesh.vertices[None], axis=-1)
    F = (peak * np.exp(-d / 4.0))[..., None] * np.array([1.0, 0.8, 0.6])
    return Model(mesh, F.astype(np.float32), rng.random((n, n)) > 0.3, rng.random(n) > 0.2,
                 np.ones(n, np.float32), 1.3, meta={"name": "t"})


@pytest.mark.parametrize("dtype, rtol", [("float32", 1e-6), ("float16", 2e-3)])
def test_round_trip(tmp_path, sphere_mesh, dtype, rtol):
    m = _model(sphere_mesh)
    write_bundle(tmp_path / "m.disco", m, dtype)
    back = load_bundle(tmp_path / "m.disco")
    assert isinstance(back.F, np.memmap)
    F = np.asarray(back.F, np.float64) * back.F_scale
    big = m.F > 1e-3 * m.F.max()
    assert np.allclose(F[big], m.F[big], rtol=rtol)
    assert np.array_equal(back.observed, m.observed) and np.array_equal(back.lit, m.lit)


def test_float16_keeps_120_db_and_large_values(tmp_path, sphere_mesh):
    m = _model(sphere_mesh, peak=1e5)  # above the half range before scaling
    m.F[0, -1] = 1e5 * 1e-6  # 120 dB below the peak
    write_bundle(tmp_path / "m.disco", m, "float16")
    back = load_bundle(tmp_path / "m.disco")
    F = np.asarray(back.F, np.float64) * back.F_scale
    assert np.all(np.isfinite(F)) and np.isclose(F.max(), m.F.max(), rtol=1e-3)
    assert np.isclose(F[0, -1, 0], 0.1, rtol=0.05)


def test_bad_bundle_rejected(tmp_path, sphere_mesh):
    write_bundle(tmp_path / "m.disco", _model(sphere_mesh))
    p = tmp_path / "m.disco" / "model.json"
    meta = json.loads(p.read_text())
    meta["schema_version"] = 7
    p.write_text(json.dumps(meta))
    with pytest.raises(SchemaError, match="schema_version 7"):
        load_bundle(tmp_path / "m.disco")
    meta["schema_version"] = 1
    meta["F"]["file"] = "../F.npy"
    p.write_text(json.dumps(meta))
    with pytest.raises(Exception, match="escapes"):
        load_bundle(tmp_path / "m.disco")


def test_F_is_written_a_block_of_rows_at_a_time(tmp_path, sphere_mesh, monkeypatch):
    """F is converted and written in blocks of rows (the peak memory of processing): the file is the
    whole F, and a sequence of blocks that leaves a gap is refused without leaving a file behind."""
    from disco_core.fsutil import atomic_save_npy_blocks
    from disco_core.model import bundle

    monkeypatch.setattr(bundle, "_WRITE_ROWS", 7)
    m = _model(sphere_mesh)
    assert m.F.shape[0] > 3 * 7
    write_bundle(tmp_path / "m.disco", m, "float32")
    assert np.array_equal(np.load(tmp_path / "m.disco" / "F.npy"), m.F)
    a = np.arange(24, dtype=np.float32).reshape(6, 4)
    with pytest.raises(ValueError, match="does not continue"):
        atomic_save_npy_blocks(tmp_path / "gap.npy", a.shape, a.dtype, [(slice(0, 2), a[:2]), (slice(3, 6), a[3:])])
    assert not list(tmp_path.glob("*gap*"))
    atomic_save_npy_blocks(tmp_path / "ok.npy", a.shape, a.dtype, [(slice(0, 2), a[:2]), (slice(2, 6), a[2:])])
    assert np.array_equal(np.load(tmp_path / "ok.npy"), a)
