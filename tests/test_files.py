"""nerfrpn_jax.files: atomic writes keep the old file on failure, modes follow the umask."""

import json
import os

import numpy as np
import pytest

from nerfrpn_jax import files


def test_failed_write_keeps_old_content_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "a.json"
    files.write_json(path, {"v": 1})
    with pytest.raises(RuntimeError):
        with files.atomic_file(path, "w") as f:
            f.write('{"v": 2')
            raise RuntimeError("interrupted")
    assert json.loads(path.read_text()) == {"v": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


@pytest.mark.parametrize("umask, expected", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_file_mode_follows_umask(tmp_path, umask, expected):
    old = os.umask(umask)
    try:
        path = files.save_npy(tmp_path / "x.npy", np.arange(3))
    finally:
        os.umask(old)
    assert os.stat(path).st_mode & 0o777 == expected


def test_json_is_strict_and_numpy_values_become_python():
    value = {"nan": float("nan"), "arr": np.array([1.5, np.inf]), 3: np.int64(7), "t": (1, 2)}
    assert files.json_value(value) == {"nan": None, "arr": [1.5, None], "3": 7, "t": [1, 2]}


def test_npz_png_bytes_round_trip(tmp_path):
    from PIL import Image

    files.save_npz(tmp_path / "a.npz", {"x": np.ones((2, 3), np.float32)}, compress=True)
    np.testing.assert_array_equal(np.load(tmp_path / "a.npz")["x"], np.ones((2, 3)))
    img = (np.arange(12, dtype=np.uint8).reshape(2, 2, 3) * 20)
    files.save_png(tmp_path / "a.png", img)
    np.testing.assert_array_equal(np.asarray(Image.open(tmp_path / "a.png")), img)
    files.write_bytes(tmp_path / "b.bin", b"\x00\x01")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    with pytest.raises(ValueError, match="mode"):
        with files.atomic_file(tmp_path / "c", "a"):
            pass
