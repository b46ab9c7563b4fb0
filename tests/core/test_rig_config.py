"""rig.toml (disco_core.rig.devices): the documented example parses, every kind of bad file is refused
with a SchemaError naming the key, and the config round-trips through its TOML writer."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from disco_core.errors import InputError, SchemaError
from disco_core.rig import GalvoProjector, GrblTurntable, Rig, load_rig, open_rig, register_driver
from disco_core.rig import devices
from disco_core.rig.devices import LaserProjector, Turntable, rig_config_from_dict

DOCS = Path(__file__).resolve().parents[2] / "docs" / "rig.md"

EXAMPLE = """
format = "disco-rig"
schema_version = 1
name = "bench 1"

[turntable]
port = "/dev/serial/by-id/usb-1a86_USB_Serial-if00-port0"
axis = "A"
invert = true
travel_deg = [-370, 370]
timeout_s = 2
retries = 4

[projector]
port = "socket://192.168.1.40:5000"
settle_timeout_s = 0.25
limit_deg = 18.5

[camera]
kind = "folder"
"""


def _write(tmp_path, text):
    p = tmp_path / "rig.toml"
    p.write_text(text)
    return p


def test_example_parses(tmp_path):
    cfg = load_rig(_write(tmp_path, EXAMPLE))
    assert cfg.name == "bench 1" and cfg.turntable.axis == "A" and cfg.turntable.invert is True
    assert cfg.turntable.travel_deg == (-370.0, 370.0) and isinstance(cfg.turntable.timeout_s, float)
    assert cfg.turntable.retries == 4 and isinstance(cfg.turntable.retries, int)
    assert cfg.projector.port == "socket://192.168.1.40:5000" and cfg.projector.limit_deg == 18.5
    assert cfg.extra == {"camera": {"kind": "folder"}}          # passed through for the camera module
    rig = open_rig(cfg)
    assert isinstance(rig, Rig) and isinstance(rig.turntable, GrblTurntable)
    assert isinstance(rig.projector, GalvoProjector)
    assert isinstance(rig.turntable, Turntable) and isinstance(rig.projector, LaserProjector)
    assert rig.turntable.sign == -1.0 and rig.turntable.axis == "A"


def test_docs_example_is_valid(tmp_path):
    """The rig.toml shown in docs/rig.md parses."""
    text = DOCS.read_text()
    m = re.search(r"```toml\n(# rig\.toml.*?)```", text, re.S)
    assert m, "docs/rig.md must show a complete rig.toml in a ```toml block starting with '# rig.toml'"
    cfg = load_rig(_write(tmp_path, m.group(1)))
    assert cfg.turntable.driver == "grbl" and cfg.projector.driver == "disco-galvo"


def test_relative_device_path_is_relative_to_the_file(tmp_path):
    cfg = load_rig(_write(tmp_path, EXAMPLE.replace('"/dev/serial/by-id/usb-1a86_USB_Serial-if00-port0"',
                                                    '"sim/turntable"')))
    assert cfg.turntable.port == str(tmp_path.resolve() / "sim" / "turntable")


def test_roundtrip_through_toml(tmp_path):
    cfg = load_rig(_write(tmp_path, EXAMPLE))
    again = load_rig(_write(tmp_path, cfg.to_toml()))
    assert again.turntable == cfg.turntable and again.projector == cfg.projector and again.extra == cfg.extra


def test_unknown_key(tmp_path):
    with pytest.raises(SchemaError, match="unknown keys \\['timeout'\\]"):
        load_rig(_write(tmp_path, EXAMPLE.replace("timeout_s = 2", "timeout = 2")))


def test_missing_port(tmp_path):
    with pytest.raises(SchemaError, match="needs port"):
        load_rig(_write(tmp_path, EXAMPLE.replace('port = "socket://192.168.1.40:5000"', "")))


def test_missing_section():
    with pytest.raises(SchemaError, match="projector"):
        rig_config_from_dict({"turntable": {"port": "/dev/ttyUSB0"}})


def test_bad_types(tmp_path):
    with pytest.raises(SchemaError, match="true or false"):
        load_rig(_write(tmp_path, EXAMPLE.replace("invert = true", 'invert = "yes"')))
    with pytest.raises(SchemaError, match="non-negative number"):
        load_rig(_write(tmp_path, EXAMPLE.replace("retries = 4", "retries = -1")))
    with pytest.raises(SchemaError, match="must be a string"):
        load_rig(_write(tmp_path, EXAMPLE.replace('axis = "A"', "axis = 3")))


def test_bad_travel(tmp_path):
    with pytest.raises(SchemaError, match="travel_deg"):
        load_rig(_write(tmp_path, EXAMPLE.replace("[-370, 370]", "[370, -370]")))


def test_wrong_version(tmp_path):
    with pytest.raises(SchemaError, match="version 2"):
        load_rig(_write(tmp_path, EXAMPLE.replace("schema_version = 1", "schema_version = 2")))


def test_not_toml(tmp_path):
    with pytest.raises(SchemaError, match="not valid TOML"):
        load_rig(_write(tmp_path, "[turntable\nport = 1"))


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_rig(tmp_path / "nope.toml")


def test_unknown_driver_and_registration(tmp_path, monkeypatch):
    monkeypatch.setattr(devices, "_DRIVERS", dict(devices._DRIVERS))     # leave the registry as found
    cfg = load_rig(_write(tmp_path, EXAMPLE.replace("[projector]", '[projector]\ndriver = "virtual"')))
    with pytest.raises(SchemaError, match="unknown projector driver 'virtual'"):
        open_rig(cfg)
    sentinel = object()
    register_driver("projector", "virtual", lambda c: sentinel)
    assert open_rig(cfg).projector is sentinel
    with pytest.raises(InputError):
        register_driver("camera", "x", lambda c: None)
