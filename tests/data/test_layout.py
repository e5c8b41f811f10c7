"""The released dataset layout: round trips, a handcrafted released scene, and bad inputs."""

import json
import math

import numpy as np
import pytest

from nerfrpn_jax.data import layout, validate
from nerfrpn_jax.data.density import DENSITY_MODES
from nerfrpn_jax.data.layout import DatasetError, MissingFileError

RES = (6, 5, 4)
BBOX_MIN = np.array([-1.0, 0.5, 0.0])
BBOX_MAX = np.array([2.0, 3.0, 2.0])  # voxel size 0.5 m on every axis
BOXES = np.array(
    [[2.0, 2.5, 1.0, 2.0, 1.0, 1.5, 0.0], [4.0, 3.0, 2.5, 3.0, 1.0, 2.0, math.pi / 6]], np.float32
)


def random_grid(rng, res=RES, density="alpha"):
    grid = rng.uniform(0, 1, (*res, 4)).astype(np.float32)
    if density == "ngp_exp":
        grid[..., 3] = rng.uniform(-5, 8, res)
    return grid


def hull_oracle(box):
    """Axis-aligned hull of one yawed box from its 4 BEV corners, float64."""
    x, y, z, w, l, h, t = (float(v) for v in box)
    c, s = math.cos(t), math.sin(t)
    xs = [x + c * a * w / 2 - s * b * l / 2 for a in (-1, 1) for b in (-1, 1)]
    ys = [y + s * a * w / 2 + c * b * l / 2 for a in (-1, 1) for b in (-1, 1)]
    return [min(xs), min(ys), z - h / 2, max(xs), max(ys), z + h / 2]


def test_round_trip_every_key(tmp_path):
    rng = np.random.default_rng(0)
    grid = random_grid(rng, density="ngp_exp")
    extra = {"scale": np.float32(1.25), "offset": np.array([0.1, 0.2, 0.3]), "from_mitsuba": np.array(True)}
    path = layout.save_scene(
        tmp_path, "room_0", grid, BBOX_MIN, BBOX_MAX, BOXES,
        density="ngp_exp", categories=["bed", "lamp"], extra=extra,
    )
    assert path == tmp_path / "features" / "room_0.npz"

    with np.load(path) as raw:
        assert set(raw.files) == {"rgbsigma", "resolution", "bbox_min", "bbox_max", "density_mode", *extra}
        assert raw["rgbsigma"].dtype == np.float32 and raw["rgbsigma"].shape == (*RES, 4)
        np.testing.assert_array_equal(raw["rgbsigma"], grid)
        np.testing.assert_array_equal(raw["resolution"], RES)
        np.testing.assert_array_equal(raw["bbox_min"], BBOX_MIN)
        np.testing.assert_array_equal(raw["bbox_max"], BBOX_MAX)
        assert raw["density_mode"].item() == "ngp_exp"
        np.testing.assert_array_equal(raw["offset"], extra["offset"])
    obb = np.load(tmp_path / "obb" / "room_0.npy")
    assert obb.dtype == np.float32
    np.testing.assert_array_equal(obb, BOXES)
    aabb = np.load(tmp_path / "aabb" / "room_0.npy")
    assert aabb.shape == (2, 6) and aabb.dtype == np.float32
    np.testing.assert_allclose(aabb, [hull_oracle(b) for b in BOXES], atol=1e-5)
    assert json.loads((tmp_path / "labels" / "room_0.json").read_text()) == ["bed", "lamp"]
    assert not list(tmp_path.rglob("*.tmp")), "atomic writes left temporary files"

    scene = layout.load_scene(tmp_path, "room_0")
    assert scene.name == "room_0" and scene.density_mode == "ngp_exp"
    assert scene.rgb.dtype == np.float32 and scene.alpha.dtype == np.float32
    np.testing.assert_array_equal(scene.rgb, grid[..., :3])
    expected_alpha = 1.0 - np.exp(-np.exp(grid[..., 3].astype(np.float64)) / 100.0)
    np.testing.assert_allclose(scene.alpha, expected_alpha, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(scene.boxes, BOXES)
    np.testing.assert_array_equal(scene.aabb, aabb)
    assert scene.categories == ["bed", "lamp"]
    assert scene.frame.resolution == RES and scene.resolution == RES
    np.testing.assert_array_equal(scene.frame.bbox_min, BBOX_MIN)
    np.testing.assert_array_equal(scene.frame.bbox_max, BBOX_MAX)
    assert set(scene.extras) == set(extra)
    assert scene.extras["scale"] == np.float32(1.25) and bool(scene.extras["from_mitsuba"])
    g = scene.grid()
    assert g.shape == (*RES, 4)
    np.testing.assert_array_equal(g[..., 3], scene.alpha)
    # Given mode equal to the recorded one is fine.
    assert layout.load_scene(tmp_path, "room_0", density="ngp_exp").density_mode == "ngp_exp"
    assert layout.list_scenes(tmp_path) == ["room_0"]


def test_uncompressed_no_labels_no_boxes(tmp_path):
    rng = np.random.default_rng(1)
    layout.save_scene(
        tmp_path, "empty", random_grid(rng), BBOX_MIN, BBOX_MAX, np.zeros((0, 7)), density="alpha", compress=False
    )
    scene = layout.load_scene(tmp_path, "empty")
    assert scene.boxes.shape == (0, 7) and scene.aabb.shape == (0, 6) and scene.categories is None


def write_released_scene(root, name, res, rows_uint8, boxes, *, write_aabb=False):
    """A scene written the way the released extractor writes it: flat z-major uint8, no mode."""
    (root / "features").mkdir(parents=True, exist_ok=True)
    (root / "obb").mkdir(exist_ok=True)
    np.savez(
        root / "features" / f"{name}.npz",
        rgbsigma=rows_uint8,
        resolution=np.array(res),
        bbox_min=np.zeros(3),
        bbox_max=np.array(res, float) * 0.1,
        scale=np.float32(1.0),
        offset=np.zeros(3),
    )
    np.save(root / "obb" / f"{name}.npy", boxes)
    if write_aabb:
        (root / "aabb").mkdir(exist_ok=True)
        np.save(root / "aabb" / f"{name}.npy", np.array([hull_oracle(b) for b in boxes]))


def test_released_flat_uint8_ngp_exp(tmp_path):
    res = (4, 3, 2)  # W, L, H
    w, l, h = res
    # Byte of row r: channel c gets (7 * r + 50 * c) % 256, so every voxel differs.
    rows = np.array([[(7 * r + 50 * c) % 256 for c in range(4)] for r in range(w * l * h)], np.uint8)
    boxes = np.array([[2.0, 1.5, 1.0, 1.0, 1.0, 1.0, 0.25]], np.float64)
    write_released_scene(tmp_path, "3dfront_0001", res, rows, boxes)

    scene = layout.load_scene(tmp_path, "3dfront_0001", density="ngp_exp")
    assert scene.rgb.shape == (4, 3, 2, 3) and scene.alpha.shape == (4, 3, 2)
    for x in range(w):
        for y in range(l):
            for z in range(h):
                r = (z * l + y) * w + x  # z-major row order
                for c in range(3):
                    assert scene.rgb[x, y, z, c] == pytest.approx(((7 * r + 50 * c) % 256) / 255.0, abs=1e-7)
                s = ((7 * r + 150) % 256) / 255.0
                assert scene.alpha[x, y, z] == pytest.approx(1.0 - math.exp(-math.exp(s) / 100.0), rel=1e-6)
    assert scene.boxes.dtype == np.float32
    np.testing.assert_allclose(scene.boxes, boxes)
    assert scene.aabb is None and scene.categories is None  # ScanNet-style: no aabb/
    assert set(scene.extras) == {"scale", "offset"}
    np.testing.assert_allclose(scene.frame.voxel_size, [0.1, 0.1, 0.1])

    with pytest.raises(DatasetError) as info:
        layout.load_scene(tmp_path, "3dfront_0001")
    message = str(info.value)
    assert "3dfront_0001.npz" in message and "required" in message
    assert all(mode in message for mode in DENSITY_MODES)


def test_released_4d_with_aabb(tmp_path):
    rng = np.random.default_rng(2)
    grid = random_grid(rng)
    (tmp_path / "features").mkdir()
    np.savez(
        tmp_path / "features" / "hs.npz",
        rgbsigma=grid, resolution=np.array(RES), bbox_min=BBOX_MIN, bbox_max=BBOX_MAX,
    )
    (tmp_path / "obb").mkdir()
    np.save(tmp_path / "obb" / "hs.npy", BOXES.astype(np.float64))
    (tmp_path / "aabb").mkdir()
    np.save(tmp_path / "aabb" / "hs.npy", np.array([hull_oracle(b) for b in BOXES]))
    scene = layout.load_scene(tmp_path, "hs", density="alpha")
    np.testing.assert_array_equal(scene.alpha, grid[..., 3])
    assert scene.aabb.shape == (2, 6)


@pytest.fixture
def good_scene(tmp_path):
    rng = np.random.default_rng(3)
    layout.save_scene(
        tmp_path, "s", random_grid(rng), BBOX_MIN, BBOX_MAX, BOXES, density="alpha", categories=["a", "b"]
    )
    return tmp_path


def rewrite_features(root, **changes):
    path = root / "features" / "s.npz"
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    for key, value in changes.items():
        if value is None:
            arrays.pop(key)
        else:
            arrays[key] = value
    np.savez(path, **arrays)


def expect_error(root, fragments, file_part, cls=DatasetError, **kwargs):
    with pytest.raises(cls) as info:
        layout.load_scene(root, "s", **kwargs)
    message = str(info.value)
    assert file_part in message, message
    for fragment in fragments:
        assert fragment in message, message
    return message


def test_missing_files(good_scene):
    with pytest.raises(MissingFileError, match=r"features[/\\]other\.npz.*not found"):
        layout.load_scene(good_scene, "other")
    (good_scene / "obb" / "s.npy").unlink()
    message = expect_error(good_scene, ["not found"], "s.npy", cls=MissingFileError)
    assert "obb" in message
    with pytest.raises(ValueError):  # also a ValueError
        layout.load_scene(good_scene, "s")


@pytest.mark.parametrize("key", ["rgbsigma", "bbox_min", "bbox_max"])
def test_missing_key(good_scene, key):
    rewrite_features(good_scene, **{key: None})
    expect_error(good_scene, ["missing key", key], "s.npz")


def test_bad_grids(good_scene):
    cases = [
        ({"rgbsigma": np.zeros((6, 5, 4), np.float32)}, ["(W, L, H, 4)", "(6, 5, 4)"]),
        ({"rgbsigma": np.zeros((6, 5, 4, 3), np.float32)}, ["(W, L, H, 4)", "(6, 5, 4, 3)"]),
        ({"rgbsigma": np.zeros((6, 5, 3, 4), np.float32)}, ["resolution mismatch", "(6, 5, 4)"]),
        ({"rgbsigma": np.zeros((100, 4), np.float32)}, ["resolution mismatch", "100 rows", "120"]),
        ({"rgbsigma": np.zeros((120, 4), np.float32), "resolution": None}, ["needs key resolution"]),
        ({"rgbsigma": np.zeros((*RES, 4), np.int32)}, ["float or uint8", "int32"]),
        ({"resolution": np.array([6, 5])}, ["resolution must be 3 positive integers"]),
        ({"bbox_max": np.array([-2.0, 3.0, 2.0])}, ["bbox_min < bbox_max"]),
        ({"density_mode": np.array("exp")}, ["unknown mode 'exp'"]),
    ]
    for changes, fragments in cases:
        with np.load(good_scene / "features" / "s.npz") as data:
            original = {k: data[k] for k in data.files}
        rewrite_features(good_scene, **changes)
        expect_error(good_scene, fragments, "s.npz")
        np.savez(good_scene / "features" / "s.npz", **original)
    layout.load_scene(good_scene, "s")  # restored


def test_non_finite_and_out_of_range_values(good_scene):
    grid = np.full((*RES, 4), 0.5, np.float32)
    grid[1, 2, 3, 0] = np.nan
    rewrite_features(good_scene, rgbsigma=grid)
    expect_error(good_scene, ["non-finite", "(1, 2, 3, 0)"], "s.npz")
    grid[1, 2, 3, 0] = 0.5
    grid[0, 0, 0, 3] = 3.0
    rewrite_features(good_scene, rgbsigma=grid)
    expect_error(good_scene, ["'alpha'", "[0, 1]"], "s.npz")
    grid[0, 0, 0, 3] = 0.5
    grid[0, 0, 0, 1] = 4.0
    rewrite_features(good_scene, rgbsigma=grid)
    expect_error(good_scene, ["RGB", "[0, 1]"], "s.npz")


def test_density_mode_disagreement(good_scene):
    expect_error(good_scene, ["'ngp_exp' was requested", "records 'alpha'"], "s.npz", density="ngp_exp")
    expect_error(good_scene, ["unknown density mode"], "s.npz", density="exp")


def test_bad_boxes(good_scene):
    obb = good_scene / "obb" / "s.npy"
    cases = [
        (np.zeros((2, 6), np.float32), ["(N, 7)", "(2, 6)"]),
        (np.zeros((7,), np.float32), ["(N, 7)", "(7,)"]),
        (np.array([[1, 1, 1, -1, 1, 1, 0]], np.float32), ["negative size"]),
        (np.array([[1, 1, np.inf, 1, 1, 1, 0]], np.float32), ["non-finite"]),
        (
            np.array([[1, 1, 1, 1, 1, 1, 0], [6.5, 1, 1, 1, 1, 1, 0]], np.float32),
            ["box 1", "outside the grid", "voxel units"],
        ),
        (np.array([[1, -0.5, 1, 1, 1, 1, 0]], np.float32), ["box 0", "outside the grid"]),
    ]
    for boxes, fragments in cases:
        np.save(obb, boxes)
        expect_error(good_scene, fragments, "s.npy")
    # A centre exactly on the grid's upper face is inside.
    np.save(obb, np.array([[6.0, 5.0, 4.0, 1, 1, 1, 0], [0, 0, 0, 1, 1, 1, 0]], np.float32))
    assert layout.load_scene(good_scene, "s").boxes.shape == (2, 7)


def test_inconsistent_aabb_and_labels(good_scene):
    np.save(good_scene / "aabb" / "s.npy", np.zeros((3, 6), np.float32))
    expect_error(good_scene, ["3 aabb boxes but 2 obb boxes"], "s.npy")
    np.save(good_scene / "aabb" / "s.npy", np.zeros((2, 5), np.float32))
    expect_error(good_scene, ["(N, 6)"], "s.npy")
    (good_scene / "aabb" / "s.npy").unlink()
    (good_scene / "labels" / "s.json").write_text('["a"]')
    expect_error(good_scene, ["1 labels but 2 boxes"], "s.json")
    (good_scene / "labels" / "s.json").write_text('{"a": 1}')
    expect_error(good_scene, ["JSON list"], "s.json")
    (good_scene / "labels" / "s.json").write_text("[")
    expect_error(good_scene, ["labels file", "invalid JSON"], "s.json")


def test_corrupt_features_file(good_scene):
    (good_scene / "features" / "s.npz").write_bytes(b"not a zip file")
    expect_error(good_scene, ["features file", "expected a .npz archive"], "s.npz")


def test_save_scene_rejects_bad_input(tmp_path):
    rng = np.random.default_rng(4)
    grid = random_grid(rng)
    def save(name="x", grid=grid, boxes=BOXES, density="alpha", **kw):
        return layout.save_scene(tmp_path, name, grid, BBOX_MIN, BBOX_MAX, boxes, density=density, **kw)

    with pytest.raises(ValueError, match="outside the grid"):
        save(boxes=BOXES * 10)
    with pytest.raises(ValueError, match="1 categories for 2 boxes"):
        save(categories=["a"])
    with pytest.raises(ValueError, match="reserved"):
        save(extra={"resolution": np.zeros(3)})
    with pytest.raises(ValueError, match="plain file stem"):
        save(name="../evil")
    with pytest.raises(ValueError, match=r"\(W, L, H, 4\)"):
        save(grid=grid[..., :3])
    with pytest.raises(ValueError, match="'sigma' needs sigma >= 0"):
        bad = grid.copy()
        bad[0, 0, 0, 3] = -1.0
        save(grid=bad, density="sigma")
    with pytest.raises(ValueError, match="unknown density mode"):
        save(density="exp")
    assert not (tmp_path / "features").exists() or not list((tmp_path / "features").iterdir())


def test_split_round_trip_and_errors(tmp_path):
    path = layout.save_split(tmp_path / "front_split.npz", ["a", "b"], ["c"], [])
    with np.load(path) as raw:
        assert set(raw.files) == {"train_scenes", "val_scenes", "test_scenes"}
        assert raw["test_scenes"].dtype.kind == "U"
    assert layout.load_split(path) == {"train": ["a", "b"], "val": ["c"], "test": []}
    with pytest.raises(ValueError, match="'b' is in both train_scenes and test_scenes"):
        layout.save_split(tmp_path / "bad.npz", ["a", "b"], [], ["b"])

    np.savez(tmp_path / "partial.npz", train_scenes=np.array(["a"]), test=np.array(["b"]))
    with pytest.raises(DatasetError, match=r"partial\.npz.*val_scenes, test_scenes.*found train_scenes, test"):
        layout.load_split(tmp_path / "partial.npz")
    with pytest.raises(MissingFileError, match="nope.npz"):
        layout.load_split(tmp_path / "nope.npz")
    objects = np.array(["a", None], dtype=object)
    np.savez(tmp_path / "obj.npz", train_scenes=objects, val_scenes=[], test_scenes=[])
    with pytest.raises(DatasetError, match=r"obj\.npz: holds object"):
        layout.load_split(tmp_path / "obj.npz")
    # bytes names (as some released splits store them) decode to str.
    np.savez(
        tmp_path / "bytes.npz",
        train_scenes=np.array([b"a"]), val_scenes=np.array([b"b"]), test_scenes=np.array([b"c"]),
    )
    assert layout.load_split(tmp_path / "bytes.npz") == {"train": ["a"], "val": ["b"], "test": ["c"]}


def test_validate_dataset(tmp_path):
    rng = np.random.default_rng(5)
    for name in ("a", "b", "c", "extra"):
        boxes = BOXES[: 1 + (name == "b")]
        layout.save_scene(tmp_path, name, random_grid(rng), BBOX_MIN, BBOX_MAX, boxes, density="alpha")
    np.save(tmp_path / "obb" / "c.npy", np.zeros((1, 5), np.float32))  # broken
    split = layout.save_split(tmp_path / "x_split.npz", ["a", "b"], ["c"], ["gone"])
    summary = validate.validate_dataset(tmp_path, split, progress=False)
    assert summary["ok"] is False
    assert summary["scenes"] == {"train": 2, "val": 1, "test": 1}
    assert summary["missing"] == {"train": [], "val": [], "test": ["gone"]}
    assert list(summary["errors"]) == ["c"] and "c.npy" in summary["errors"]["c"]
    assert summary["unlisted"] == ["extra"]
    assert summary["loaded"] == 2 and summary["n_boxes"] == 3 and summary["boxes_per_scene"] == 1.5
    assert summary["resolutions"] == {"6x5x4": 2} and summary["density_modes"] == {"alpha": 2}
    assert 0.3 < summary["mean_alpha"] < 0.7
    json.dumps(summary)  # serialisable for the CLI

    # A wrong density flag is reported for every scene instead of passing silently.
    bad_flag = validate.validate_dataset(tmp_path, split, density="relu", progress=False)
    assert set(bad_flag["errors"]) == {"a", "b", "c"} and "'relu' was requested" in bad_flag["errors"]["a"]

    good = layout.save_split(tmp_path / "good_split.npz", ["a"], ["b"], ["extra"])
    summary = validate.validate_dataset(tmp_path, good, progress=False)
    assert summary["ok"] is True and summary["unlisted"] == ["c"]


def test_density_warning_flags_a_wrong_mode(tmp_path):
    """Alpha data read as ngp_exp loads (any real value is a valid raw density) but looks empty."""
    rng = np.random.default_rng(6)
    grid = random_grid(rng)
    grid[..., 3] = (rng.uniform(0, 1, RES) < 0.1).astype(np.float32)  # 10% opaque voxels
    (tmp_path / "features").mkdir()
    np.savez(tmp_path / "features" / "r.npz", rgbsigma=grid, bbox_min=BBOX_MIN, bbox_max=BBOX_MAX)
    (tmp_path / "obb").mkdir()
    np.save(tmp_path / "obb" / "r.npy", BOXES)
    split = layout.save_split(tmp_path / "s_split.npz", ["r"], [], [])
    right = validate.validate_dataset(tmp_path, split, density="alpha", progress=False)
    assert right["ok"] and right["warnings"] == {}
    # The file records no mode, so reading it as ngp_exp (alpha <= 0.027 everywhere) stops and
    # names the mode that fits; a mode recorded in the file is trusted and only warned about.
    wrong = validate.validate_dataset(tmp_path, split, density="ngp_exp", progress=False)
    assert not wrong["ok"] and "looks empty" in wrong["errors"]["r"] and "pass --density alpha" in wrong["errors"]["r"]
    np.savez(tmp_path / "features" / "r.npz", rgbsigma=grid, bbox_min=BBOX_MIN, bbox_max=BBOX_MAX,
             density_mode="ngp_exp")
    recorded = validate.validate_dataset(tmp_path, split, progress=False)
    assert recorded["ok"] and "looks empty" in recorded["warnings"]["r"] and "'ngp_exp'" in recorded["warnings"]["r"]
    assert validate.density_warning(np.ones((4, 4)), "relu").endswith("check the density mode")


def test_load_features_needs_no_ground_truth(good_scene):
    (good_scene / "obb" / "s.npy").unlink()
    features = good_scene / "features" / "s.npz"
    alone = layout.load_features(features)
    assert alone.name == "s" and alone.boxes.shape == (0, 7) and alone.categories is None
    with np.load(features) as raw:
        np.testing.assert_array_equal(alone.rgb, raw["rgbsigma"][..., :3])
    assert alone.frame.resolution == alone.alpha.shape
    with pytest.raises(MissingFileError, match="none.npz: features file not found"):
        layout.load_features(good_scene / "features" / "none.npz")
    rewrite_features(good_scene, bbox_max=None)
    with pytest.raises(DatasetError, match="s.npz: missing key"):
        layout.load_features(features)
