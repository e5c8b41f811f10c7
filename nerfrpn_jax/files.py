"""Writing files and folders so that a reader never sees half of one.

The one owner of how nerfrpn-jax writes to disk; every module that saves something uses it.

* `atomic_file(path)`: a file object on a temporary sibling (``.NAME.XXXX.tmp``) that replaces
  ``path`` with ``os.replace`` only when the block ends without an exception; on any exception
  (Ctrl-C included) the temporary file is removed and ``path`` keeps its old content.
* `write_json`, `write_text`, `write_bytes`, `save_npy`, `save_npz`, `save_png`,
  `save_figure`: the common formats through `atomic_file`. JSON is strict (NaN / inf -> null,
  numpy values -> Python values).
* File modes follow the process umask (``0o666 & ~umask``), as ``open()`` would give; the
  temporary files `tempfile.mkstemp` makes are 0600 and are widened before the rename.
* `staged_dir(path)`: a folder of results written whole or not at all: the work fills a
  temporary sibling, which replaces ``path`` only on success (whatever ``path`` held before is
  then gone, so nothing stale stays beside the new files).
* `check_output_file`, `check_output_dir`: checks made BEFORE any work, so a run never finds
  out at the end that it cannot write its results.
* `read_json`, `read_npz`, `read_npy`: reading with every failure (missing, truncated,
  corrupt, wrong kind of file, missing key) turned into an `InputError` naming the file.

It imports only `nerfrpn_jax.errors`, so every layer may use it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import threading
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from nerfrpn_jax.errors import InputError, MissingInputError, OutputError

_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    with _UMASK_LOCK:
        mask = os.umask(0)
        os.umask(mask)
    return mask


def file_mode() -> int:
    """The mode a new file gets under the current umask (``0o666 & ~umask``)."""
    return 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Yields a file object (``mode`` "wb" or "w") whose content replaces ``path`` atomically.

    The parent folder is created. Nothing is written to ``path`` if the block raises.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_file: mode must be 'wb' or 'w', found {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, file_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def json_value(value: Any) -> Any:
    """``value`` with NaN / inf -> None and numpy scalars / arrays -> Python values."""
    if isinstance(value, Mapping):
        return {str(k): json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_value(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_value(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: str | os.PathLike, obj: Any, indent: int = 1) -> Path:
    """Writes ``obj`` as strict JSON (see `json_value`) plus a newline; returns the path."""
    text = json.dumps(json_value(obj), indent=indent, allow_nan=False) + "\n"
    return write_text(path, text)


def write_text(path: str | os.PathLike, text: str) -> Path:
    with atomic_file(path, "w") as f:
        f.write(text)
    return Path(path)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with atomic_file(path) as f:
        f.write(data)
    return Path(path)


def save_npy(path: str | os.PathLike, array: np.ndarray) -> Path:
    """``np.save`` without pickles."""
    with atomic_file(path) as f:
        np.save(f, np.asarray(array), allow_pickle=False)
    return Path(path)


def save_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], compress: bool = False) -> Path:
    with atomic_file(path) as f:
        (np.savez_compressed if compress else np.savez)(f, **arrays)
    return Path(path)


def save_png(path: str | os.PathLike, image: np.ndarray, compress_level: int = 6) -> Path:
    """Writes a (H, W) or (H, W, 3|4) uint8 array as a PNG."""
    from PIL import Image

    with atomic_file(path) as f:
        Image.fromarray(np.asarray(image)).save(f, format="PNG", compress_level=compress_level)
    return Path(path)


def save_figure(fig, path: str | os.PathLike, **savefig_kwargs) -> Path:
    """Saves a matplotlib figure (format from the suffix) and closes it, whatever happens."""
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        with atomic_file(path) as f:
            fig.savefig(f, format=path.suffix.lstrip(".").lower() or "png", **savefig_kwargs)
    finally:
        plt.close(fig)
    return path


# ----------------------------------------------------------------------------- outputs


def _nearest_existing(path: Path) -> Path:
    """The deepest existing ancestor of ``path`` (``path`` itself if it exists)."""
    path = path.absolute()
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _check_creatable(path: Path, option: str) -> None:
    anchor = _nearest_existing(path.parent if not path.exists() else path)
    if anchor.exists() and not anchor.is_dir() and anchor != path:
        raise OutputError(f"{option} {path}: cannot be created under {anchor}, which is a file")
    folder = anchor if anchor.is_dir() else anchor.parent
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{option} {path}: {folder} is not writable")


def check_output_file(path: str | os.PathLike, option: str = "--out", suffixes: tuple[str, ...] = ()) -> Path:
    """Checks that a result file can be written at ``path`` (its folder creatable and
    writable, ``path`` not a folder, the suffix one of ``suffixes`` when given)."""
    path = Path(path)
    if suffixes and path.suffix.lower() not in suffixes:
        raise OutputError(f"{option} {path}: expected a file name ending in {' or '.join(suffixes)}")
    if path.is_dir():
        raise OutputError(f"{option} {path}: is a folder, expected a file name")
    _check_creatable(path, option)
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError(f"{option} {path}: exists and is not writable")
    return path


def is_empty_dir(path: Path) -> bool:
    return path.is_dir() and not any(path.iterdir())


def check_output_dir(path: str | os.PathLike, option: str = "--out", overwrite: bool = False) -> Path:
    """Checks that a folder of results can be written at ``path``: creatable and writable, and
    new or empty unless ``overwrite`` (then its old content is replaced, see `staged_dir`)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{option} {path}: is a file, expected a folder")
    _check_creatable(path, option)
    if path.exists() and not is_empty_dir(path) and not overwrite:
        raise OutputError(f"{option} {path}: exists and is not empty (pass --overwrite to replace it)")
    return path


@contextlib.contextmanager
def staged_dir(path: str | os.PathLike, overwrite: bool = False, option: str = "--out") -> Iterator[Path]:
    """Yields an empty temporary sibling of ``path`` to fill; on success it becomes ``path``.

    On an exception (Ctrl-C included) the temporary folder is removed and ``path`` is as it was.
    On success an existing ``path`` (allowed only when empty or with ``overwrite``) is moved
    aside, the new folder renamed into place, and the old one deleted: a reader sees the old
    results or the new ones, never a mixture.
    """
    path = check_output_dir(path, option, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".staging"))
    try:
        os.chmod(tmp, 0o777 & ~_umask())
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if path.exists():
        old = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".old"))
        os.rmdir(old)
        os.replace(path, old)
    os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def clear_dir(path: str | os.PathLike) -> Path:
    """Empties the folder ``path`` (creating it if absent); for runs that write in place."""
    path = Path(path)
    if path.exists():
        for child in path.iterdir():
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    path.mkdir(parents=True, exist_ok=True)
    return path


# ----------------------------------------------------------------------------- inputs


def _check_input_file(path: Path, what: str, error: type[InputError]) -> None:
    if not path.exists():
        missing = error if issubclass(error, MissingInputError) else MissingInputError
        raise missing(f"{what} {path}: no such file")
    if path.is_dir():
        raise error(f"{what} {path}: is a folder, expected a file")


_MAGIC = {b"PK\x03\x04": "a .npz archive", b"PK\x05\x06": "a .npz archive (empty)",
          b"\x93NUMPY": "a .npy array", b"\x89PNG": "a PNG image", b"\x1f\x8b": "a gzip file",
          b"\xff\xd8\xff": "a JPEG image"}


def sniff(path: Path) -> str:
    """What the first bytes of ``path`` say it is ("an empty file", "a .npz archive", ...)."""
    with open(path, "rb") as f:
        head = f.read(8)
    if not head:
        return "an empty file"
    for magic, kind in _MAGIC.items():
        if head.startswith(magic):
            return kind
    return "a file of unknown kind"


def read_json(path: str | os.PathLike, what: str = "file", error: type[InputError] = InputError) -> Any:
    """The parsed JSON at ``path``; errors (of class ``error``) name ``what`` and the file."""
    path = Path(path)
    _check_input_file(path, what, error)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as e:
        raise error(f"{what} {path}: not a text (JSON) file ({e.reason} at byte {e.start})") from e
    except json.JSONDecodeError as e:
        raise error(f"{what} {path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from e
    except OSError as e:
        raise error(f"{what} {path}: cannot be read ({e.strerror or e})") from e


def read_npz(path: str | os.PathLike, what: str = "file", keys: Iterator[str] | None = None,
             required: tuple[str, ...] = (), error: type[InputError] = InputError,
             allow_pickle: bool = False) -> dict[str, np.ndarray]:
    """Arrays of the ``.npz`` at ``path`` (``keys`` only when given), without pickles unless
    ``allow_pickle``.

    Raises ``error`` (an `InputError`) naming the file for a missing, truncated or corrupt
    archive, a file of another kind (``.npy``, PNG, ...), an object array, or a ``required``
    key that is absent.
    """
    path = Path(path)
    _check_input_file(path, what, error)
    kind = sniff(path)
    if not kind.startswith("a .npz"):
        raise error(f"{what} {path}: is {kind}, expected a .npz archive")
    try:
        with np.load(path, allow_pickle=allow_pickle) as data:
            found = list(data.files)
            missing = [k for k in required if k not in found]
            if missing:
                raise error(f"{what} {path}: lacks key(s) {', '.join(missing)}; found "
                            f"{', '.join(found) or 'none'}")
            return {k: np.asarray(data[k]) for k in (found if keys is None else [k for k in keys if k in found])}
    except InputError:
        raise
    except (zipfile.BadZipFile, EOFError, OSError, ValueError, KeyError) as e:
        if "allow_pickle" in str(e) or "Object arrays" in str(e):
            raise error(f"{what} {path}: holds object (pickled) arrays, which are not read") from e
        raise error(f"{what} {path}: not a readable .npz archive ({type(e).__name__}: {e})") from e


def read_npy(path: str | os.PathLike, what: str = "file", mmap: bool = False,
             error: type[InputError] = InputError) -> np.ndarray:
    """The array of the ``.npy`` at ``path``, without pickles; errors (``error``) name the file."""
    path = Path(path)
    _check_input_file(path, what, error)
    kind = sniff(path)
    if kind != "a .npy array":
        raise error(f"{what} {path}: is {kind}, expected a .npy array")
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (EOFError, OSError, ValueError) as e:
        if "allow_pickle" in str(e) or "Object arrays" in str(e):
            raise error(f"{what} {path}: holds an object (pickled) array, which is not read") from e
        raise error(f"{what} {path}: not a readable .npy array ({type(e).__name__}: {e})") from e
