"""A bundle is replaced whole or not at all: a crash while writing leaves the old bundle (or, between the two
renames of a system without an atomic exchange, the complete new one), never the old model.json with a new F;
and a bundle whose fields or values are out of range is refused by name when it is loaded."""
from __future__ import annotations

import os

import numpy as np
import pytest

from disco_core import fsutil
from disco_core.model.bundle import Model, load_bundle, write_bundle


@pytest.fixture
def model(sphere_mesh):
    N = sphere_mesh.n_vertices
    rng = np.random.default_rng(0)
    F = (rng.random((N, N, 3)) * 1e-3).astype(np.float32)
    return Model(mesh=sphere_mesh, F=F, observed=rng.random((N, N)) > 0.5, lit=np.ones(N, bool),
                 confidence=np.ones(N, np.float32), eta=1.3, meta={"name": "t"})


def _leftovers(path):
    return sorted(p.name for p in path.parent.iterdir() if p.name.startswith(f".{path.name}."))


def test_rewrite_replaces_the_bundle_in_one_step(model, tmp_path):
    p = tmp_path / "m.disco"
    write_bundle(p, model, "float32")
    write_bundle(p, model, "float16")
    m = load_bundle(p)
    assert m.meta["F"]["dtype"] == "float16" and not (p / fsutil.COMPLETE_MARKER).exists()
    assert np.allclose(np.asarray(m.F, np.float64) * m.F_scale, model.F, rtol=2e-3, atol=1e-9)
    assert _leftovers(p) == []


def test_a_crash_before_the_commit_keeps_the_old_bundle(model, tmp_path, monkeypatch):
    p = tmp_path / "m.disco"
    write_bundle(p, model, "float32")

    def crash(staged, path):
        raise KeyboardInterrupt  # killed with the new bundle fully staged, nothing committed
    monkeypatch.setattr("disco_core.model.bundle.commit_folder", crash)
    with pytest.raises(KeyboardInterrupt):
        write_bundle(p, model, "float16")
    m = load_bundle(p)
    assert m.meta["F"]["dtype"] == "float32" and np.array_equal(np.asarray(m.F), model.F)
    monkeypatch.undo()
    write_bundle(p, model, "float16")  # the next write cleans up what the crash left
    assert _leftovers(p) == [] and load_bundle(p).meta["F"]["dtype"] == "float16"


def test_a_crash_between_two_renames_recovers_the_new_bundle(model, tmp_path, monkeypatch):
    p = tmp_path / "m.disco"
    write_bundle(p, model, "float32")
    monkeypatch.setattr(fsutil, "_exchange", lambda a, b: False)  # a system without an atomic exchange
    real = os.rename
    calls = {"n": 0}

    def rename(a, b):
        calls["n"] += 1
        if calls["n"] == 2:  # the old bundle moved aside, the new one not yet in place
            raise KeyboardInterrupt
        return real(a, b)
    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(KeyboardInterrupt):
        write_bundle(p, model, "float16")
    monkeypatch.setattr(os, "rename", real)
    assert not p.exists()
    m = load_bundle(p)  # the complete staged bundle is moved into place
    assert m.meta["F"]["dtype"] == "float16" and p.is_dir()


def test_a_file_in_the_way_is_named(model, tmp_path):
    (tmp_path / "m.disco").write_text("x")
    with pytest.raises(Exception, match="in the way"):
        write_bundle(tmp_path / "m.disco", model)


def _edit(p, fn):
    import json

    meta = json.loads((p / "model.json").read_text())
    fn(meta)
    (p / "model.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("edit, match", [
    (lambda m: m["F"].update(scale=float("nan")), "scale"),
    (lambda m: m["F"].update(scale=0), "scale"),
    (lambda m: m["F"].update(scale=True), "scale"),
    (lambda m: m.update(eta="x"), "eta"),
    (lambda m: m.update(eta=True), "eta"),
    (lambda m: m.update(eta=0.5), "eta"),
    (lambda m: m["files"].pop("lit"), "'lit'"),
    (lambda m: m.update(files=[1]), "'files'"),
    (lambda m: m["F"].update(dtype="float16"), "says F.dtype"),
    (lambda m: m["F"].update(file="a\0b"), "'file'"),
])
def test_bad_model_json_fields_are_refused(model, tmp_path, edit, match):
    from disco_core.errors import SchemaError

    p = write_bundle(tmp_path / "m.disco", model)
    _edit(p, edit)
    with pytest.raises(SchemaError, match=match):
        load_bundle(p)


@pytest.mark.parametrize("value, match", [(np.nan, "NaN or Inf"), (np.inf, "NaN or Inf"), (-1.0, "negative entries")])
def test_bad_F_entries_are_refused_with_their_row(model, tmp_path, value, match):
    from disco_core.errors import SchemaError

    p = write_bundle(tmp_path / "m.disco", model)
    F = np.load(p / "F.npy")
    F[7, 3, 1] = value
    np.save(p / "F.npy", F)
    with pytest.raises(SchemaError, match=f"{match} \\(row 7\\)"):
        load_bundle(p)
    assert load_bundle(p, check_values=False).F.shape == F.shape  # the caller may skip the pass
