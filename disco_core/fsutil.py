"""Atomic writes and safe paths (DESIGN.md, "Files")."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import InputError


try:  # the same CRC-32 as zlib's, ~3x faster (ISA-L); every frame read is checked with it
    from isal.isal_zlib import crc32 as _crc32
except ImportError:  # pragma: no cover - isal is a dependency; zlib where its wheel is missing
    from zlib import crc32 as _crc32


def crc32(data) -> int:
    """zlib's CRC-32 of a bytes-like object (ISA-L's implementation where installed)."""
    return int(_crc32(data))


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_json(path: str | Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def atomic_save_npy(path: str | Path, arr: np.ndarray) -> None:
    """``np.save`` through a temp file + rename (never pickles: object arrays are refused)."""
    arr = np.asarray(arr)
    if arr.dtype == object:
        raise InputError("refusing to save an object array", str(path))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.save(f, arr, allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_save_npy_blocks(path: str | Path, shape: tuple, dtype, blocks) -> None:
    """Write an ``.npy`` of ``shape`` and ``dtype`` through a temp file + rename, filled by ``blocks``: an
    iterable of ``(row_slice, array)`` covering the first axis in order. Memory: one block at a time."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dtype = np.dtype(dtype)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.lib.format.write_array_header_1_0(f, {"descr": np.lib.format.dtype_to_descr(dtype),
                                                     "fortran_order": False, "shape": tuple(shape)})
            start = 0
            for rows, arr in blocks:
                arr = np.ascontiguousarray(arr, dtype)
                if rows.start != start or arr.shape != (rows.stop - rows.start, *shape[1:]):
                    raise ValueError(f"block {rows} of shape {arr.shape} does not continue {path} at row {start}")
                f.write(arr.tobytes())
                start = rows.stop
            if start != shape[0]:
                raise ValueError(f"blocks end at row {start} of {shape[0]} for {path}")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_npy(path: str | Path, mmap: bool = False) -> np.ndarray:
    """Load a ``.npy`` without pickles; optionally memory-mapped read-only."""
    path = Path(path)
    if not path.is_file():
        raise InputError("array file not found", str(path))
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, EOFError, OSError, SyntaxError, TypeError) as exc:  # a bad header raises any of them
        raise InputError(f"cannot read array (empty, truncated or not a .npy file): {exc}", str(path),
                         "re-create the file (re-run the command that wrote it)") from exc
    except Exception as exc:  # tokenize.TokenError and other parser errors of a corrupt header
        raise InputError(f"cannot read array header: {type(exc).__name__}: {exc}", str(path),
                         "re-create the file (re-run the command that wrote it)") from exc


def read_json(path: str | Path, strict: bool = False) -> dict:
    """A JSON object from ``path``. ``strict`` (files a person may edit: capture manifests): duplicate keys,
    ``NaN`` / ``Infinity`` literals and runaway nesting are refused (:func:`disco_core.schema.loads`)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", str(path))
    try:
        raw = path.read_text()
        if strict:
            from .schema import loads

            obj = loads(raw, str(path))
        else:
            obj = json.loads(raw)
    except RecursionError as exc:
        raise InputError("JSON nested too deeply", str(path)) from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid JSON: {exc}", str(path)) from exc
    if not isinstance(obj, dict):
        raise InputError("expected a JSON object at the top level", str(path))
    return obj


def safe_join(root: str | Path, rel: str, where: str = "") -> Path:
    """``root / rel`` that refuses absolute paths and ``..`` escapes (manifests cannot leave their folder)."""
    root = Path(root).resolve()
    if not isinstance(rel, str) or not rel or os.path.isabs(rel):
        raise InputError(f"path {rel!r} must be relative to its folder", where or str(root))
    if "\0" in rel or any(len(part) > 255 for part in rel.replace("\\", "/").split("/")):
        raise InputError(f"path {rel[:60]!r}... holds a NUL byte or a name longer than 255 characters",
                         where or str(root), "use ordinary file names")
    p = (root / rel).resolve()
    if p != root and root not in p.parents:
        raise InputError(f"path {rel!r} escapes its folder {root}", where or str(root),
                         "keep every file inside the dataset or bundle folder")
    return p


#: the marker a staged folder gets once everything in it is written (:func:`commit_folder`)
COMPLETE_MARKER = ".complete"


def staging_folder(path: str | Path) -> Path:
    """A new, empty sibling folder ``.NAME.writing-<token>`` to write a folder's new contents into before
    :func:`commit_folder` puts it at ``path``. What earlier writes left (a crash) is cleaned up first: a
    complete staged folder where ``path`` is missing is moved into place (:func:`recover_folder`), other
    staged folders and old folders a swap left behind are removed."""
    import secrets
    import shutil

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recover_folder(path)
    for d in list(path.parent.glob(f".{path.name}.writing-*")) + list(path.parent.glob(f".{path.name}.old-*")):
        if d.is_dir():
            shutil.rmtree(d, ignore_errors=True)
    staged = path.with_name(f".{path.name}.writing-{secrets.token_hex(4)}")
    staged.mkdir()
    return staged


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``); False where that is not
    available (other systems, old kernels, file systems without it)."""
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_fdcwd, rename_exchange = -100, 2
    return fn(at_fdcwd, os.fsencode(str(a)), at_fdcwd, os.fsencode(str(b)), rename_exchange) == 0


def commit_folder(staged: Path, path: str | Path) -> None:
    """Put the finished folder ``staged`` (:func:`staging_folder`) at ``path``, replacing what was there.

    The staged folder is marked complete first. Then: a rename where ``path`` is new; an atomic exchange
    where the system has one (Linux); elsewhere two renames. A crash between those two leaves no folder at
    ``path`` but a complete staged one, which :func:`recover_folder` moves into place."""
    import secrets
    import shutil

    path = Path(path)
    (staged / COMPLETE_MARKER).write_bytes(b"")
    fsync_dir(staged)
    if not path.exists():
        os.rename(staged, path)
    elif _exchange(staged, path):
        shutil.rmtree(staged, ignore_errors=True)  # now the old contents
    else:
        old = path.with_name(f".{path.name}.old-{secrets.token_hex(4)}")
        os.rename(path, old)
        os.rename(staged, path)
        shutil.rmtree(old, ignore_errors=True)
    (path / COMPLETE_MARKER).unlink(missing_ok=True)
    fsync_dir(path.parent)


def recover_folder(path: str | Path) -> bool:
    """Where ``path`` is missing after a crash inside :func:`commit_folder`, move the complete staged folder
    into place; True when it did."""
    path = Path(path)
    if path.exists():
        return False
    done = [d for d in path.parent.glob(f".{path.name}.writing-*") if (d / COMPLETE_MARKER).is_file()]
    if not done:
        return False
    os.rename(max(done, key=lambda d: (d / COMPLETE_MARKER).stat().st_mtime), path)
    (path / COMPLETE_MARKER).unlink(missing_ok=True)
    return True


def fsync_dir(path: str | Path) -> None:
    """fsync a folder's entry table (POSIX; a no-op where folders cannot be opened)."""
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# ---------------------------------------------------------------------------------------- checkpoint states

#: what a checkpoint state may be made of: numpy's and scipy.sparse's reconstruction, and classes (never
#: functions) of disco_core; anything else in the file is refused (:func:`load_state`)
_STATE_CALLABLES = {("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
                    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
                    ("numpy", "ndarray"), ("numpy", "dtype"), ("builtins", "set"), ("builtins", "frozenset"),
                    ("builtins", "slice"), ("collections", "OrderedDict"), ("copyreg", "_reconstructor"),
                    ("builtins", "object"), ("numpy._core.numeric", "_frombuffer"),
                    ("numpy.core.numeric", "_frombuffer")}


def save_state(path: str | Path, obj) -> None:
    """Pickle a checkpoint state (arrays, counters, this package's accumulators) atomically."""
    import pickle

    atomic_write_bytes(path, pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def load_state(path: str | Path):
    """A state written by :func:`save_state`, read by an unpickler that resolves only numpy arrays and
    dtypes, scipy.sparse matrices and disco_core classes: a file that names anything else (a crafted
    checkpoint that would run code) is refused with ``InputError``. Missing or damaged files raise
    ``InputError`` too; callers that can recompute treat it as "no checkpoint"."""
    import importlib
    import pickle

    class _Restricted(pickle.Unpickler):
        def find_class(self, module: str, name: str):
            if (module, name) in _STATE_CALLABLES:
                return super().find_class(module, name)
            if module.startswith(("disco_core.", "scipy.sparse.")) or module.startswith("numpy.dtypes"):
                obj = getattr(importlib.import_module(module), name, None)
                if isinstance(obj, type):
                    return obj
            raise pickle.UnpicklingError(f"{module}.{name} is not allowed in a checkpoint")

    path = Path(path)
    try:
        with open(path, "rb") as f:
            return _Restricted(f).load()
    except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ValueError, TypeError, ImportError) as exc:
        raise InputError(f"cannot read checkpoint: {exc}", str(path), "delete it to start that stage again") from exc
