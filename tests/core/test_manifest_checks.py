"""A capture manifest with a wrong type, a non-finite or out-of-range number, a bad pose, an unknown key,
a duplicate key or runaway nesting is refused with a message naming the file and the item — never a
traceback, never a silently different capture."""
from __future__ import annotations

import json

import numpy as np
import pytest

from disco_core.capture.dataset import CaptureDataset
from disco_core.cli import main
from disco_core.errors import DiscoError
from test_capture_format import _tiny_dataset


@pytest.fixture
def capture(tmp_path, sphere_mesh):
    return _tiny_dataset(tmp_path / "cap", sphere_mesh)


def _edit(root, fn):
    p = root / "manifest.json"
    m = json.loads(p.read_text())
    fn(m)
    p.write_text(json.dumps(m))


def _cam(m):
    return m["views"][0]["camera"]


MUTATIONS = [
    (lambda m: m.update(eta="x"), "eta"),
    (lambda m: m.update(eta=True), "eta"),
    (lambda m: m.update(eta=0), "eta"),
    (lambda m: m.update(eta=-1), "eta"),
    (lambda m: m.update(eta=1e308), "eta"),
    (lambda m: m.update(value_per_radiance=True), "value_per_radiance"),
    (lambda m: m.update(value_per_radiance=0), "value_per_radiance"),
    (lambda m: m.update(views={"a": 1}), "'views'"),
    (lambda m: m.update(views=[]), "'views'"),
    (lambda m: m.update(views=[5]), "view 0"),
    (lambda m: m.update(white_balance=[1, 1]), "white_balance"),
    (lambda m: m.update(white_balance=[1, True, 1]), "white_balance"),
    (lambda m: m.update(beam_radius_mm=-1), "beam_radius_mm"),
    (lambda m: m["lasers"][0].update(power_mw=True), "power_mw"),
    (lambda m: m["lasers"][1].update(power_mw=-3), "power_mw"),
    (lambda m: _cam(m).update(width=1e9), "width"),
    (lambda m: _cam(m).update(width=-4), "width"),
    (lambda m: _cam(m).update(width=32.5), "width"),
    (lambda m: _cam(m).update(height="24"), "height"),
    (lambda m: _cam(m).update(height=1e6), "height"),  # once a minutes-long hang
    (lambda m: _cam(m).update(K=[[0, 0, 16], [0, 0, 12], [0, 0, 1]]), "intrinsic"),
    (lambda m: _cam(m).update(K=[1, 2, 3]), "'K'"),
    (lambda m: _cam(m).update(R=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]), "not a rotation"),
    (lambda m: _cam(m).update(R=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "not a rotation"),
    (lambda m: _cam(m).update(t=[0, 0]), "'t'"),
    (lambda m: _cam(m).update(zoom=2), "unknown key 'zoom'"),
    (lambda m: m["views"][0].update(lasers=[1, 0]), "sorted"),
    (lambda m: m["views"][0].update(lasers=[0, True]), "integers"),
    (lambda m: m["views"][0].update(lit_imagee="x"), "did you mean 'lit_image'"),
    (lambda m: m["views"][0]["projector"].update(R=[[0, 0, 0]] * 3), "not a rotation"),
    (lambda m: m["views"][0].update(index=3), "index"),
    (lambda m: m.update(mesh="a\0b"), "'mesh'"),
    (lambda m: m.update(value_per_radiancee=2.0), "did you mean 'value_per_radiance'"),
    (lambda m: m.update(wavelengths=[1, 2, 3]), "unknown key 'wavelengths'"),
]


@pytest.mark.parametrize("edit, match", MUTATIONS)
def test_bad_manifest_fields_are_refused_by_name(capture, edit, match):
    _edit(capture, edit)
    with pytest.raises(DiscoError, match=match) as e:
        CaptureDataset(capture)
    assert "manifest.json" in str(e.value)


def test_nan_pose_is_refused(capture):
    text = (capture / "manifest.json").read_text()
    m = json.loads(text)
    m["views"][0]["camera"]["t"][0] = float("nan")  # json.dumps writes the NaN literal
    (capture / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DiscoError, match="NaN is not a JSON number"):
        CaptureDataset(capture)


def test_duplicate_keys_and_deep_nesting_are_refused(capture, capsys):
    p = capture / "manifest.json"
    text = p.read_text()
    p.write_text(text.replace('"eta": 1.3', '"eta": 1.3, "eta": 1.5'))
    with pytest.raises(DiscoError, match="duplicate key 'eta'"):
        CaptureDataset(capture)
    p.write_text('{"a": ' * 100_000 + "1" + "}" * 100_000)
    with pytest.raises(DiscoError, match="nested too deeply"):
        CaptureDataset(capture)
    assert main(["validate", str(capture)]) == 2  # one clean line through the CLI
    err = capsys.readouterr().err
    assert "nested too deeply" in err and "Traceback" not in err


@pytest.mark.parametrize("edit", [
    lambda m: m.update(value_per_radiance=1e-320),  # a subnormal: once a RuntimeWarning before the error
    lambda m: m.update(eta=float("inf")),
    lambda m: _cam(m).update(K=[[1e308, 0, 16], [0, 1e308, 12], [0, 0, 1]]),
    lambda m: m["views"][0]["projector"].update(position=[1e300, 1e300, 1e300]),
])
def test_bad_manifests_end_in_one_line_without_warnings(capture, capsys, edit, recwarn):
    """Through the CLI a bad capture is one clean error line: no traceback and no warning printed before it
    (pytest makes warnings errors; ``recwarn`` records any that are filtered)."""
    _edit(capture, edit)
    rc = main(["process", str(capture), "--out", str(capture.parent / "out.disco")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and err and err[-1].startswith("disco process: error:"), err
    assert not [l for l in err if "Traceback" in l or "Warning" in l], err
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_the_untouched_manifest_still_loads(capture):
    ds = CaptureDataset(capture)
    assert len(ds.views) == 1 and np.allclose(ds.manifest.white_balance, 1)


def test_validate_finds_unjournaled_frames_and_bad_journal_lines(capture, capsys):
    assert main(["validate", str(capture)]) == 0
    assert "all journaled" in capsys.readouterr().out
    j = capture / "journal.jsonl"
    lines = j.read_text().splitlines()
    j.write_text("\n".join(l for l in lines if '"laser": 1' not in l or '"color": "g"' not in l) + "\n")
    assert main(["validate", str(capture)]) == 2
    assert "colour g laser 1 is in the manifest but not in the journal" in capsys.readouterr().err
    for bad in ("5", "null", '{"file": "frames/v000/r_00000.exr"}'):
        j.write_text("\n".join([bad] + lines) + "\n")
        assert main(["validate", str(capture)]) == 2
        err = capsys.readouterr().err
        assert "journal line 1" in err and "Traceback" not in err
    j.write_bytes(b"\xff\xfe" + "\n".join(lines).encode())
    assert main(["validate", str(capture)]) == 2
    assert "UTF-8" in capsys.readouterr().err


def test_frames_linked_out_of_the_capture_are_refused(capture, tmp_path):
    from disco_core.errors import FrameError

    ds = CaptureDataset(capture)
    f = ds.frame_path(0, "r", 0)
    outside = tmp_path / "elsewhere.exr"
    outside.write_bytes(f.read_bytes())
    f.unlink()
    f.symlink_to(outside)
    with pytest.raises(FrameError, match="symbolic link"):
        ds.read_frames(0, "r", [0])
    f.unlink()
    f.write_bytes(outside.read_bytes())
    folder = capture / "frames" / "v000"
    moved = tmp_path / "v000"
    folder.rename(moved)
    folder.symlink_to(moved, target_is_directory=True)
    with pytest.raises(DiscoError, match="escapes"):
        CaptureDataset(capture).read_frames(0, "r", [0])


def test_corrupt_arrays_meshes_and_names_are_refused(tmp_path, capsys):
    from disco_core.fsutil import load_npy, safe_join
    from disco_core.geometry.mesh import load_mesh

    for name, data in (("empty.npy", b""), ("head.npy", b"\x93NUMPY\x01\x00\x10\x00{'descr': '<f4', 'fo"),
                       ("junk.npy", b"not an array at all")):
        (tmp_path / name).write_bytes(data)
        with pytest.raises(DiscoError, match="cannot read array"):
            load_npy(tmp_path / name)
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                      "property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                                      "end_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n")
    with pytest.raises(DiscoError, match="face names vertex 7 of 3"):
        load_mesh(tmp_path / "bad.ply")
    for rel in ("a\0b.exr", "x" * 300 + ".exr"):
        with pytest.raises(DiscoError, match="NUL byte or a name longer"):
            safe_join(tmp_path, rel)


def test_absurd_light_intensity_is_refused(tmp_path):
    from disco_core.specs.lights import load_lights

    p = tmp_path / "l.toml"
    p.write_text('[[lights]]\nname = "k"\ntype = "point"\nposition = [100.0, 0.0, 50.0]\nintensity = [1e308, 1, 1]\n')
    with pytest.raises(DiscoError, match="intensity"):
        load_lights(p)


def test_deep_validation_decodes_every_frame(capture, capsys):
    from disco_core.capture.exr import write_frame
    from disco_core.capture.dataset import frame_crc

    ds = CaptureDataset(capture)
    p = ds.frame_path(0, "b", 1)
    write_frame(p, np.full((24, 32), np.float32(7.0)), "half", "rle")
    j = capture / "journal.jsonl"  # a journaled, checksummed frame of the wrong size passes the checksums...
    lines = [json.loads(l) for l in j.read_text().splitlines()]
    for e in lines:
        if e.get("file") == "frames/v000/b_00001.exr":
            e["crc32"] = frame_crc(p)
    j.write_text("\n".join(json.dumps(e) for e in lines) + "\n")
    assert main(["validate", str(capture)]) == 0
    write_frame(p, np.full((5, 5), np.float32(7.0)), "half", "rle")
    for e in lines:
        if e.get("file") == "frames/v000/b_00001.exr":
            e["crc32"] = frame_crc(p)
    j.write_text("\n".join(json.dumps(e) for e in lines) + "\n")
    capsys.readouterr()
    assert main(["validate", str(capture)]) == 0  # ...and only --deep decodes it
    assert main(["validate", "--deep", str(capture)]) == 2
    assert "image size" in capsys.readouterr().err
