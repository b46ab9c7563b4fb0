"""End to end through the CLI: simulate -> process -> evaluate, scored against the ground truth
under a camera and lights the capture never used."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from disco_core.cli import main
from disco_core.model.bundle import load_bundle

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def pebble(tmp_path_factory):
    d = tmp_path_factory.mktemp("pebble")
    trimesh.creation.icosphere(subdivisions=3, radius=12.0).export(d / "pebble.ply")
    shutil.copy(DATA / "pebble_scene.toml", d / "scene.toml")
    assert main(["--quiet", "simulate", str(d / "scene.toml"), "--out", str(d / "capture")]) == 0
    assert main(["--quiet", "process", str(d / "capture"), "--out", str(d / "pebble.disco")]) == 0
    assert main(["--quiet", "evaluate", str(d / "pebble.disco"), "--scene", str(d / "scene.toml"),
                 "--out", str(d / "eval")]) == 0
    return d


def test_truth_is_kept_apart_from_the_capture(pebble):
    assert (pebble / "capture.truth").is_dir()
    assert not any(p.name.startswith("laser_hits") for p in (pebble / "capture").rglob("*"))


def test_recovered_model_matches_ground_truth(pebble):
    m = json.loads((pebble / "eval" / "metrics.json").read_text())
    # holes are really filled: part of F was never measured
    assert 0.05 < m["F.observed_fraction"] < 0.8
    # relit under held-out lights, from a held-out camera, against the continuous ground truth
    # (a perfect F scores ~0.04 here: Gouraud interpolation of per-pixel heterogeneity)
    assert m["relight.smooth.rel_rmse"] < 0.10
    assert m["relight.side.rel_rmse"] < 0.10
    assert 0.93 < m["relight.smooth.mean_ratio"] < 1.07
    for f in ("relight_smooth.png", "figure4_column.png"):
        assert (pebble / "eval" / f).stat().st_size > 1000


def test_F_entries_and_column_energy_against_truth(pebble):
    from disco_core.simulate.scene import load_scene
    from disco_core.simulate.truth_throughput import truth_F

    scene = load_scene(pebble / "scene.toml")
    model = load_bundle(pebble / "pebble.disco")
    cols = np.arange(0, model.mesh.n_vertices, 10)
    Ft = truth_F(model.mesh, scene.material, cols)
    F = np.asarray(model.F[:, cols], np.float64) * model.F_scale
    A = model.mesh.vertex_areas[:, None, None]
    energy = (A * F).sum(0) / (A * Ft).sum(0)  # exitant flux per column and channel
    assert 0.9 < np.median(energy) < 1.1
    d = np.linalg.norm(model.mesh.vertices[:, None] - model.mesh.vertices[cols][None], axis=-1)
    far = (d > 8) & (d < 15) & np.asarray(model.observed)[:, cols]
    err = np.abs(np.log(np.maximum(F[far], 1e-12)) - np.log(Ft[far]))
    assert far.sum() > 1000 and np.median(err) < 0.35


def test_bundle_is_valid_and_finite(pebble, capsys):
    model = load_bundle(pebble / "pebble.disco")
    assert np.all(np.isfinite(model.F)) and float(np.min(model.F)) >= 0
    assert np.allclose(model.F, np.swapaxes(model.F, 0, 1), rtol=1e-4, atol=1e-12)  # reciprocity
    assert main(["validate", str(pebble / "pebble.disco")]) == 0
    assert main(["validate", str(pebble / "capture")]) == 0
    assert "frames" in capsys.readouterr().out


@pytest.mark.slow
def test_process_resumes_from_checkpoint(pebble, tmp_path, monkeypatch):
    """A run killed after the global term resumes from its checkpoint: no resampling, fit or fill again,
    and the same F as an uninterrupted run."""
    from disco_core.process import pipeline
    from disco_core.process.pipeline import process_capture

    out = tmp_path / "again.disco"

    def killed(*a, **k):
        raise KeyboardInterrupt("killed during the local pass")

    monkeypatch.setattr(pipeline, "estimate_local", killed)
    with pytest.raises(KeyboardInterrupt):
        process_capture(pebble / "capture", out, progress=None)
    assert (out.with_name(out.name + ".work") / "global" / "checkpoint.json").is_file()
    monkeypatch.undo()
    second = process_capture(pebble / "capture", out)
    assert not {"resample", "prior_fit", "residual"} & set(second["stages"])
    assert second["global"].get("resumed")
    a, b = load_bundle(out), load_bundle(pebble / "pebble.disco")
    assert np.allclose(np.asarray(a.F), np.asarray(b.F))


def test_paper_estimator_resumes_from_its_checkpoint(pebble, tmp_path):
    from disco_core.capture.dataset import CaptureDataset
    from disco_core.process.global_term import GlobalOptions
    from disco_core.process.pipeline import ProcessOptions, _capture_fingerprint, _save_checkpoint, process_capture
    from disco_core.process.resample import resample_capture

    out = tmp_path / "paper.disco"
    opts = ProcessOptions(global_term=GlobalOptions(estimator="paper"))
    opts.local.kernel_size, opts.detail = 0, False
    ds = CaptureDataset(pebble / "capture")
    _save_checkpoint(out.with_name(out.name + ".work"), _capture_fingerprint(ds), resample_capture(ds))
    second = process_capture(pebble / "capture", out, opts)
    assert "resample" not in second["stages"] and second["resample"].get("resumed")
    assert second["global"]["estimator"] == "paper"


def test_cli_reports_bad_input_with_exit_code_2(tmp_path, capsys):
    assert main(["process", str(tmp_path / "nothing"), "--out", str(tmp_path / "x.disco")]) == 2
    err = capsys.readouterr().err
    assert "capture folder not found" in err and str(tmp_path / "nothing") in err


@pytest.mark.slow
def test_compact_F_through_process_and_evaluate(pebble, tmp_path):
    """``disco process --f-dtype compact`` writes the H-matrix F, ``disco validate`` and ``disco evaluate``
    read it, and the relit errors stay those of the dense model (the compact F's own error is ~1e-3)."""
    from disco_core.model.compact import CompactF

    out = tmp_path / "compact.disco"
    assert main(["--quiet", "process", str(pebble / "capture"), "--out", str(out), "--f-dtype", "compact",
                 "--no-resume"]) == 0
    assert isinstance(load_bundle(out).F, CompactF) and not (out / "F.npy").exists()
    assert main(["validate", str(out)]) == 0
    assert main(["--quiet", "evaluate", str(out), "--scene", str(pebble / "scene.toml"), "--out",
                 str(tmp_path / "eval")]) == 0
    dense = json.loads((pebble / "eval" / "metrics.json").read_text())
    comp = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    for light in ("smooth", "side"):
        assert abs(comp[f"relight.{light}.rel_rmse"] - dense[f"relight.{light}.rel_rmse"]) < 0.005
        assert abs(comp[f"relight.{light}.mean_ratio"] / dense[f"relight.{light}.mean_ratio"] - 1) < 0.005


@pytest.mark.slow
def test_F_formed_on_disk_is_the_F_formed_in_memory(pebble, tmp_path, monkeypatch):
    """A large F is formed into a memory map in the work folder (a bounded working set); the model is the
    same as when it is formed in memory."""
    from disco_core.process import global_term

    monkeypatch.setattr(global_term, "F_MEMORY_MAX_BYTES", 0)
    out = tmp_path / "ondisk.disco"
    assert main(["--quiet", "process", str(pebble / "capture"), "--out", str(out), "--no-resume",
                 "--kernel-size", "0", "--closure-frames", "0"]) == 0
    assert not (tmp_path / "ondisk.disco.work").exists()
    np.testing.assert_array_equal(np.asarray(load_bundle(out).F), np.asarray(load_bundle(pebble / "pebble.disco").F))
