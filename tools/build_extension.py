#!/usr/bin/env python3
"""Build the DISCO Blender extension: one zip per platform, ``dist/disco-<version>-<platform>.zip``.

    python tools/build_extension.py                      # linux-x64, windows-x64, macos-arm64
    python tools/build_extension.py --platform linux-x64
    python tools/build_extension.py --no-wheels --dist /tmp/x   # no wheels (tests: the env has them)

Steps per platform:

1. resolve the runtime wheels for each Python Blender embeds (``PYTHONS``: CPython 3.11 for Blender
   4.2 LTS - 5.0, CPython 3.13 for 5.1 and later) on that platform (``pip install --dry-run --report``
   with ``--only-binary=:all: --python-version X.Y --platform ...``), with Blender's numpy pinned so every
   wheel works with the numpy that Blender ships (numpy itself is left out: Blender has it). A wheel
   that serves both (pure Python, or the stable ABI) is listed once;
2. download them with ``pip download`` into ``wheels/<platform>/`` (git-ignored; a rebuild with the
   same request reuses the files without asking the registry — ``--refresh`` asks again);
3. copy ``__init__.py``, ``blender_manifest.toml``, ``disco_addon/``, ``operators/`` and ``disco_core/``
   (no tests, tools or docs; no ``__pycache__``) and the wheels into ``build/extension/<platform>/``,
   adding ``platforms`` and the ``wheels`` list to the copied manifest (the repository's manifest has
   neither: they are build outputs, never written by hand);
4. zip that folder.

How Blender picks the wheels (``bl_pkg``'s ``_extensions_wheel_filter_for_this_system``, Blender 4.2 and
later): at install it keeps the listed wheels whose platform tag matches the running system (any
``manylinux`` of the same architecture, any ``macosx`` of the same architecture) and whose Python tag is
the running Python's (``cp311`` on 3.11; ``py3``; a stable-ABI ``cp3X-abi3`` wheel on 3.X and later), and
installs only those into its own site-packages. So one zip per platform carries the cp311 and the cp313
wheels side by side; ``tests/blender/test_extension.py`` installs a zip with a cp311 and a cp313 wheel of
one probe module and checks that the running Blender imports its own Python's.

What the extension needs at run time, and why (``RUNTIME``): scipy (sparse matrices and ndimage:
mesh adjacency, the atlas, relighting), trimesh (PLY meshes, ray casting), rtree (trimesh's own ray
caster, used where embreex is missing), OpenEXR (EXR frames and slides), pyserial (pure Python, 90 kB:
the plan export uses ``disco_core.rig.plan``, and importing ``disco_core.rig`` imports its serial
transport); optional embreex (Embree ray casting, ~500x faster; where no wheel exists trimesh falls
back to its slow caster — embreex's Apple-silicon wheel needs macOS 13, so on macOS 12 it fails to
load and the fallback is used). Left out: numpy (Blender ships 1.26), xatlas (the atlas is built by
``disco process``, in a ``python -m`` subprocess an extension cannot provide), opencv (calibration,
outside Blender; ~50 MB a platform), tqdm (CLI progress), matplotlib (report figures),
fast-simplification (benchmarks). tests/blender/test_extension.py imports the built zip with those
blocked and runs the extension's ``disco_core`` calls.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: the files and folders of the extension, relative to the repository root
CONTENT = ("__init__.py", "blender_manifest.toml", "disco_addon", "operators", "disco_core")
#: runtime distributions (name as in pyproject.toml) and whether the build fails without them
RUNTIME = {"scipy": True, "trimesh": True, "rtree": True, "OpenEXR": True, "pyserial": True, "embreex": False}
#: the Pythons Blender embeds and the numpy requirement the wheels must work with: Blender 4.2 - 5.0 embed
#: CPython 3.11 with numpy 1.26.4 (bpy 4.5's metadata: numpy >= 1.26, < 2); 5.1 and later CPython 3.13
#: with numpy 2 (bpy 5.3.1's metadata: numpy >= 2.2, < 3)
PYTHONS = {"3.11": "numpy==1.26.4", "3.13": "numpy>=2.2,<3"}
#: Blender platform -> pip platform tags for the required wheels and for the optional ones. Blender 4.2+
#: needs glibc 2.28 on Linux; scipy's Apple-silicon wheels need macOS 12, embreex's macOS 13
PLATFORMS = {
    "linux-x64": (("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"),
                  ("manylinux_2_28_x86_64", "manylinux_2_27_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64")),
    "windows-x64": (("win_amd64",), ("win_amd64",)),
    "macos-arm64": (("macosx_12_0_arm64",), ("macosx_13_0_arm64",)),
}
SKIP_DIRS = {"__pycache__"}
SKIP_SUFFIXES = (".pyc", ".pyo")


class BuildError(RuntimeError):
    pass


def version() -> str:
    """The version in ``disco_core/__init__.py``, which the manifest must repeat."""
    m = re.search(r'^__version__\s*=\s*"([^"]+)"', (ROOT / "disco_core" / "__init__.py").read_text(), re.M)
    if not m:
        raise BuildError("no __version__ in disco_core/__init__.py")
    return m.group(1)


def manifest_text() -> str:
    text = (ROOT / "blender_manifest.toml").read_text(encoding="utf-8")
    data = tomllib.loads(text)
    for key in ("wheels", "platforms"):
        if key in data:
            raise BuildError(f"blender_manifest.toml has a '{key}' key: remove it, the build writes it")
    if data.get("version") != version():
        raise BuildError(f"blender_manifest.toml says version {data.get('version')!r}, disco_core says "
                         f"{version()!r}: make them equal")
    return text


def requirements() -> dict[str, str]:
    """Name -> requirement string from pyproject.toml's dependencies, for the names in RUNTIME."""
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    out = {}
    for d in deps:
        name = re.split(r"[<>=!~\[; ]", d, maxsplit=1)[0]
        if name in RUNTIME:
            out[name] = d.split(";")[0].strip()
    missing = set(RUNTIME) - set(out)
    if missing:
        raise BuildError(f"pyproject.toml does not list {sorted(missing)}")
    return out


def _pip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pip", *args], capture_output=True, text=True)


def _tags(tags) -> list[str]:
    return [a for t in tags for a in ("--platform", t)]


def _python_args(py: str) -> list[str]:
    return ["--python-version", py, "--implementation", "cp", "--abi", "cp" + py.replace(".", ""), "--abi", "abi3",
            "--abi", "none"]


def resolve(specs: list[str], tags, py: str) -> list[dict]:
    """``[{"name", "version", "filename", "sha256"}]`` the wheels pip chooses for ``specs`` on ``tags`` for
    CPython ``py`` (numpy pinned to Blender's, :data:`PYTHONS`; numpy itself not returned)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        r = _pip("install", "--quiet", "--dry-run", "--ignore-installed", "--report", str(report),
                 "--only-binary=:all:", *_python_args(py), *_tags(tags), PYTHONS[py], *specs)
        if r.returncode != 0:
            raise BuildError(f"pip could not resolve {specs} for Python {py} on {list(tags)}:\n"
                             f"{r.stderr.strip()[-1500:]}")
        items = json.loads(report.read_text())["install"]
    out = []
    for it in items:
        name = it["metadata"]["name"]
        if name.lower() == "numpy":
            continue
        url = it["download_info"]["url"]
        out.append({"name": name, "version": it["metadata"]["version"], "filename": url.rsplit("/", 1)[-1], "py": py,
                    "sha256": it["download_info"].get("archive_info", {}).get("hash", "").partition("=")[2]})
    return out


def _sha256(p: Path) -> str:
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def fetch_wheels(platform: str, cache: Path, refresh: bool = False) -> list[Path]:
    """The platform's runtime wheels in ``cache/<platform>/`` (downloaded when missing)."""
    req_tags, opt_tags = PLATFORMS[platform]
    reqs = requirements()
    d = cache / platform
    d.mkdir(parents=True, exist_ok=True)
    key = json.dumps({"reqs": reqs, "tags": [req_tags, opt_tags], "pythons": PYTHONS}, sort_keys=True)
    lock = d / "resolved.json"
    if lock.is_file() and not refresh:
        saved = json.loads(lock.read_text())
        if saved.get("key") == key and all((d / w["filename"]).is_file() for w in saved["wheels"]):
            return [d / w["filename"] for w in saved["wheels"]]
    wheels = []
    for py in PYTHONS:
        wheels += resolve([s for n, s in reqs.items() if RUNTIME[n]], req_tags, py)
        for name, spec in reqs.items():
            if RUNTIME[name]:
                continue
            try:
                wheels += [w for w in resolve([spec], opt_tags, py) if w["name"].lower() == name.lower()]
            except BuildError:
                print(f"  {platform}, Python {py}: no {name} wheel; the extension works without it (see the module "
                      "docstring)")
    seen, unique = set(), []
    for w in wheels:
        if w["filename"] not in seen:
            seen.add(w["filename"])
            unique.append(w)
    optional = {n.lower() for n, required in RUNTIME.items() if not required}
    need = [w for w in unique if not (d / w["filename"]).is_file()]
    for py in PYTHONS:
        for tags, group in ((req_tags, [w for w in need if w["name"].lower() not in optional and w["py"] == py]),
                            (opt_tags, [w for w in need if w["name"].lower() in optional and w["py"] == py])):
            if not group:
                continue
            r = _pip("download", "--quiet", "--no-deps", "--only-binary=:all:", *_python_args(py), *_tags(tags),
                     "--dest", str(d), *[f"{w['name']}=={w['version']}" for w in group])
            if r.returncode != 0:
                raise BuildError(f"pip download failed for {platform}, Python {py}:\n{r.stderr.strip()[-1500:]}")
    for w in unique:
        p = d / w["filename"]
        if not p.is_file():
            raise BuildError(f"pip did not fetch {w['filename']} for {platform}")
        if w["sha256"] and _sha256(p) != w["sha256"]:
            raise BuildError(f"{p} does not match the registry's sha256: delete it and build again")
    lock.write_text(json.dumps({"key": key, "wheels": unique}, indent=1))
    return [d / w["filename"] for w in unique]


def _manifest_with(text: str, platform: str | None, wheels: list[Path]) -> str:
    """The manifest text with ``platforms`` and ``wheels`` inserted before its first table."""
    lines = ["# --- written by tools/build_extension.py ---"]
    if platform is not None:
        lines.append(f'platforms = ["{platform}"]')
    if wheels:
        lines.append("wheels = [")
        lines += [f'  "./wheels/{w.name}",' for w in wheels]
        lines.append("]")
    block = "\n".join(lines) + "\n\n"
    m = re.search(r"^\[", text, re.M)
    out = text[:m.start()] + block + text[m.start():] if m else text + "\n" + block
    data = tomllib.loads(out)  # still valid, and the keys are top-level
    assert data.get("wheels", []) == [f"./wheels/{w.name}" for w in wheels]
    return out


def _copy_tree(src: Path, dst: Path) -> None:
    for p in sorted(src.rglob("*")):
        rel = p.relative_to(src)
        if any(part in SKIP_DIRS for part in rel.parts) or p.suffix in SKIP_SUFFIXES:
            continue
        if p.is_dir():
            (dst / rel).mkdir(parents=True, exist_ok=True)
        elif p.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(p, dst / rel)


def stage(folder: Path, platform: str | None, wheels: list[Path]) -> Path:
    """Lay the extension out in ``folder`` (emptied first)."""
    text = manifest_text()
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    for name in CONTENT:
        src = ROOT / name
        if src.is_dir():
            _copy_tree(src, folder / name)
        elif name != "blender_manifest.toml":
            shutil.copy2(src, folder / name)
    (folder / "blender_manifest.toml").write_text(_manifest_with(text, platform, wheels), encoding="utf-8")
    if wheels:
        (folder / "wheels").mkdir()
        for w in wheels:
            shutil.copy2(w, folder / "wheels" / w.name)
    return folder


def zip_folder(folder: Path, out: Path) -> Path:
    """Zip ``folder``'s contents (paths relative to it, sorted; wheels stored, the rest deflated)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".zip.part")
    with zipfile.ZipFile(tmp, "w") as z:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                comp = zipfile.ZIP_STORED if p.suffix == ".whl" else zipfile.ZIP_DEFLATED
                z.write(p, p.relative_to(folder).as_posix(), compress_type=comp)
    tmp.replace(out)
    return out


def build(platforms: list[str] | None, dist: Path, build_dir: Path, cache: Path, no_wheels: bool = False,
          refresh: bool = False) -> list[Path]:
    """Build the zips; returns their paths. ``no_wheels``: one zip without wheels or platforms."""
    v = version()
    if no_wheels:
        folder = stage(build_dir / "nowheels", None, [])
        return [zip_folder(folder, dist / f"disco-{v}-nowheels.zip")]
    out = []
    for p in platforms or list(PLATFORMS):
        if p not in PLATFORMS:
            raise BuildError(f"unknown platform {p!r}: use one of {sorted(PLATFORMS)}")
        wheels = fetch_wheels(p, cache, refresh)
        folder = stage(build_dir / p, p, wheels)
        out.append(zip_folder(folder, dist / f"disco-{v}-{p}.zip"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--platform", action="append", choices=sorted(PLATFORMS),
                    help="build for this platform (repeat; default: all)")
    ap.add_argument("--no-wheels", action="store_true",
                    help="one zip without wheels (for an environment that already has the dependencies)")
    ap.add_argument("--dist", type=Path, default=ROOT / "dist", help="where the zips go (default: dist/)")
    ap.add_argument("--build", type=Path, default=ROOT / "build" / "extension", help="staging folder")
    ap.add_argument("--cache", type=Path, default=ROOT / "wheels", help="wheel cache (default: wheels/)")
    ap.add_argument("--refresh", action="store_true", help="resolve and download the wheels again")
    a = ap.parse_args(argv)
    try:
        for z in build(a.platform, a.dist, a.build, a.cache, a.no_wheels, a.refresh):
            print(f"{z}  ({z.stat().st_size / 1e6:.1f} MB)")
    except BuildError as exc:
        print(f"build_extension: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
