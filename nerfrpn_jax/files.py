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

This module imports nothing from the package, so every layer may use it.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
import threading
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

_UMASK_LOCK = threading.Lock()


def file_mode() -> int:
    """The mode a new file gets under the current umask (``0o666 & ~umask``)."""
    with _UMASK_LOCK:
        mask = os.umask(0)
        os.umask(mask)
    return 0o666 & ~mask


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
