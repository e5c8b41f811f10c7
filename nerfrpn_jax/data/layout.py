"""Reading and writing the released NeRF-RPN dataset layout (the QA report over a whole
split is `nerfrpn_jax.data.validate`).

::

    <root>/
      features/<scene>.npz   rgbsigma (W, L, H, 4), resolution (3,), bbox_min (3,), bbox_max (3,)
                             [+ density_mode, scale, offset, from_mitsuba, ...]
      obb/<scene>.npy        (N, 7) boxes x, y, z, w, l, h, theta in VOXELS of the grid
      aabb/<scene>.npy       (N, 6) xmin, ymin, zmin, xmax, ymax, zmax in voxels (absent on ScanNet)
      labels/<scene>.json    list of N category names (nerfrpn-jax addition, ignored elsewhere)
      <name>_split.npz       train_scenes, val_scenes, test_scenes (arrays of scene names)

``rgbsigma`` axes are (x, y, z) = (W, L, H), z up; channels R, G, B in [0, 1] and a density
in one of the conventions of `nerfrpn_jax.data.density`. Voxel coordinates follow
`nerfrpn_jax.boxes.GridFrame`: voxel i covers [i, i + 1) and bbox_min/bbox_max (metres)
are the grid's outer faces. ``density_mode`` is our addition: a scalar string recording
the density convention, so that loading does not depend on remembering a flag.

Accepted released variants on load: a flat (W * L * H, 4) ``rgbsigma`` in z-major order
(reshaped (H, L, W, 4) and transposed, which needs ``resolution``), uint8 grids (the
whole array is divided by 255 before the density conversion), and a missing ``aabb/``.
Every problem raises `DatasetError` (a ValueError) naming the file and key.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.errors import InputError, MissingInputError
from nerfrpn_jax.boxes import AABB_DIM, BOX_DIM, GridFrame, axis_aligned_hull, validate_boxes
from nerfrpn_jax.data.density import DENSITY_MODES, check_density_mode, check_plausible, density_to_alpha

FEATURES_DIR, OBB_DIR, AABB_DIR, LABELS_DIR = "features", "obb", "aabb", "labels"
SPLITS = ("train", "val", "test")
SPLIT_KEYS = tuple(f"{s}_scenes" for s in SPLITS)
SPLIT_SUFFIX = "_split.npz"
RESERVED_KEYS = ("rgbsigma", "resolution", "bbox_min", "bbox_max", "density_mode")

# Box centres may sit this far (voxels) outside [0, res] before they count as outside
# the grid (float rounding of boxes converted from metres).
CENTRE_TOLERANCE_VOXELS = 1e-3
# RGB values may exceed [0, 1] by this much (float rounding); they are then clipped.
RGB_TOLERANCE = 1e-3


class DatasetError(InputError):
    """A dataset file is missing, malformed or inconsistent (the message names it)."""


class MissingFileError(DatasetError, MissingInputError):
    """A file the layout requires does not exist."""


class DensityWarning(UserWarning):
    """A grid read with a density mode under which no mode makes it look like a room."""


@dataclasses.dataclass
class LabelledGrid:
    """One scene of the released layout, in the detector's conventions.

    Attributes:
      name: scene name (file stem).
      rgb: (W, L, H, 3) float32 colours in [0, 1].
      alpha: (W, L, H) float32 opacity in [0, 1] (density converted per ``density_mode``).
      boxes: (N, 7) float32 oriented boxes (x, y, z, w, l, h, theta) in voxels.
      frame: the grid's world <-> voxel map (metres <-> voxels).
      density_mode: the convention the stored density channel was in.
      categories: N category names, or None when the scene has no labels file.
      aabb: (N, 6) float32 axis-aligned boxes in voxels as stored in ``aabb/``, or None.
      extras: the remaining arrays of the features file (e.g. scale, offset), unchanged.
    """

    name: str
    rgb: np.ndarray
    alpha: np.ndarray
    boxes: np.ndarray
    frame: GridFrame
    density_mode: str
    categories: list[str] | None = None
    aabb: np.ndarray | None = None
    extras: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def resolution(self) -> tuple[int, int, int]:
        """(W, L, H) voxels."""
        return self.frame.resolution

    def grid(self) -> np.ndarray:
        """(W, L, H, 4) float32: R, G, B, alpha (the detector's input)."""
        return np.concatenate([self.rgb, self.alpha[..., None]], axis=-1)


# ----------------------------------------------------------------------------- paths


def features_path(root, name: str) -> Path:
    return Path(root) / FEATURES_DIR / f"{name}.npz"


def obb_path(root, name: str) -> Path:
    return Path(root) / OBB_DIR / f"{name}.npy"


def aabb_path(root, name: str) -> Path:
    return Path(root) / AABB_DIR / f"{name}.npy"


def labels_path(root, name: str) -> Path:
    return Path(root) / LABELS_DIR / f"{name}.json"


def scene_location(path) -> tuple[Path, str] | None:
    """(root, name) when ``path`` is ``ROOT/features/NAME.npz`` (this layout), else None."""
    path = Path(path)
    if path.suffix == ".npz" and path.parent.name == FEATURES_DIR:
        return path.parent.parent, path.stem
    return None


def read_grid_frame(path, what: str = "--bbox-from") -> GridFrame:
    """The `GridFrame` of a features file without reading its grid into alpha: bbox_min,
    bbox_max (metres) and the resolution key or the (W, L, H, 4) rgbsigma's shape."""
    data = files.read_npz(path, what, required=("bbox_min", "bbox_max"), error=DatasetError)
    lo, hi = np.asarray(data["bbox_min"], np.float64), np.asarray(data["bbox_max"], np.float64)
    if "resolution" in data:
        res = tuple(int(v) for v in np.asarray(data["resolution"]).reshape(-1))
    elif "rgbsigma" in data and data["rgbsigma"].ndim == 4:
        res = tuple(data["rgbsigma"].shape[:3])
    else:
        raise DatasetError(f"{what} {path}: needs a resolution key or a (W, L, H, 4) rgbsigma")
    try:
        return GridFrame(tuple(lo), tuple(hi), res)
    except ValueError as e:
        raise DatasetError(f"{what} {path}: {e}") from e


def check_scene_name(name: str) -> str:
    """``name`` if it is a plain file stem (no directory part), else ValueError."""
    if not isinstance(name, str) or not name or name != Path(name).name or name in (".", ".."):
        raise ValueError(f"scene name must be a plain file stem, found {name!r}")
    return name


# ----------------------------------------------------------------------------- write


def save_scene(
    root,
    name: str,
    rgbsigma,
    bbox_min,
    bbox_max,
    boxes,
    *,
    density: str,
    categories: Sequence[str] | None = None,
    extra: Mapping[str, Any] | None = None,
    compress: bool = True,
) -> Path:
    """Writes one scene in the released layout (every file atomically).

    Args:
      root: dataset directory (created if needed).
      name: scene name, the file stem.
      rgbsigma: (W, L, H, 4) grid, channels R, G, B in [0, 1] and the density in
        convention ``density``; stored as float32.
      bbox_min, bbox_max: (3,) world coordinates (metres) of the grid's outer faces.
      boxes: (N, 7) oriented boxes in VOXELS of this grid; centres inside [0, res].
      density: the convention of the density channel, one of `DENSITY_MODES` (recorded
        in the file as ``density_mode``).
      categories: optional N category names, written to ``labels/<name>.json``.
      extra: optional further arrays for the features file (e.g. scale, offset).
      compress: use ``np.savez_compressed`` (readable by every npz reader).

    Returns:
      the path of the features file. The box files are written first, the features
      file last, so a scene is listed by `list_scenes` only once it is complete.

    Raises:
      ValueError: malformed input (shapes, non-finite values, densities impossible for
        the mode, boxes outside the grid, categories of the wrong length, reserved keys
        in ``extra``).
    """
    check_scene_name(name)
    check_density_mode(density)
    where = f"save_scene({name!r})"
    grid = np.asarray(rgbsigma)
    if grid.ndim != 4 or grid.shape[-1] != 4:
        raise ValueError(f"{where}: rgbsigma must be (W, L, H, 4), found {grid.shape}")
    grid = grid.astype(np.float32)
    _check_finite(grid, f"{where}: rgbsigma")
    _check_rgb(grid[..., :3], f"{where}: rgbsigma")
    density_to_alpha(grid[..., 3], density, source=f"{where}: rgbsigma")
    resolution = np.asarray(grid.shape[:3], np.int64)
    frame = GridFrame(bbox_min, bbox_max, tuple(int(v) for v in resolution))
    obb = _check_boxes(boxes, resolution, f"{where}: boxes")
    if categories is not None:
        categories = [str(c) for c in categories]
        if len(categories) != len(obb):
            raise ValueError(f"{where}: {len(categories)} categories for {len(obb)} boxes")
    arrays = {
        "rgbsigma": grid,
        "resolution": resolution,
        "bbox_min": np.asarray(frame.bbox_min, np.float64),
        "bbox_max": np.asarray(frame.bbox_max, np.float64),
        "density_mode": np.array(density),
    }
    for key, value in (extra or {}).items():
        if key in RESERVED_KEYS:
            raise ValueError(f"{where}: extra key {key!r} is reserved ({', '.join(RESERVED_KEYS)})")
        arrays[key] = np.asarray(value)

    files.save_npy(obb_path(root, name), obb)
    files.save_npy(aabb_path(root, name), np.asarray(axis_aligned_hull(obb), np.float32).reshape(-1, AABB_DIM))
    if categories is not None:
        files.write_json(labels_path(root, name), categories)
    path = features_path(root, name)
    files.save_npz(path, arrays, compress)
    return path


def save_split(path, train: Sequence[str], val: Sequence[str], test: Sequence[str]) -> Path:
    """Writes a split file (keys train_scenes, val_scenes, test_scenes) atomically.

    Raises ValueError if a scene name appears in more than one split.
    """
    path = Path(path)
    lists = {k: [str(n) for n in names] for k, names in zip(SPLIT_KEYS, (train, val, test))}
    seen: dict[str, str] = {}
    for key, names in lists.items():
        for n in names:
            if n in seen:
                raise ValueError(f"save_split: scene {n!r} is in both {seen[n]} and {key}")
            seen[n] = key
    # np.array([]) would be float64; keep an (empty) unicode array so readers get strings.
    files.save_npz(path, {k: np.array(v, dtype=np.str_) for k, v in lists.items()}, compress=False)
    return path


# ------------------------------------------------------------------------------ read


def resolve_split_file(root, split_file: str = "") -> Path:
    """The split file: ``split_file`` if given (relative paths are taken under ``root`` when
    they do not exist as given), else the only ``*_split.npz`` directly in ``root``.

    Raises:
      MissingFileError: no such file, or no / several candidates in ``root``.
    """
    root = Path(root)
    if split_file:
        path = Path(split_file)
        if not path.is_file() and not path.is_absolute() and (root / path).is_file():
            path = root / path
        if not path.is_file():
            raise MissingFileError(f"split file {split_file} not found (also looked under {root})")
        return path
    if not root.is_dir():
        raise MissingFileError(f"dataset root {root} not found")
    candidates = sorted(root.glob(f"*{SPLIT_SUFFIX}"))
    if len(candidates) != 1:
        found = ", ".join(p.name for p in candidates) or "none"
        raise MissingFileError(
            f"{root}: expected exactly one *{SPLIT_SUFFIX} (found {found}); name one (--config.data.split_file, --split-file)"
        )
    return candidates[0]


def load_split(path, *, allow_pickle: bool = False) -> dict[str, list[str]]:
    """Reads a split file -> dict(train=[...], val=[...], test=[...]) of scene names.

    Raises:
      MissingFileError: the file does not exist.
      DatasetError: unreadable file or a missing key (naming the keys found).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{path}: split file not found")
    data = files.read_npz(path, "split file", required=SPLIT_KEYS, error=DatasetError, allow_pickle=allow_pickle)
    return {s: _names(data[k], path, k) for s, k in zip(SPLITS, SPLIT_KEYS)}


def _names(array: np.ndarray, path: Path, key: str) -> list[str]:
    array = np.asarray(array).reshape(-1)
    out = []
    for v in array.tolist():
        if isinstance(v, bytes):
            v = v.decode()
        if not isinstance(v, str):
            raise DatasetError(f"{path}: key {key}: scene names must be strings, found {v!r}")
        out.append(v)
    return out


def list_scenes(root) -> list[str]:
    """Sorted names of the scenes with a features file under ``root``."""
    d = Path(root) / FEATURES_DIR
    if not d.is_dir():
        raise MissingFileError(f"{d}: features directory not found")
    return sorted(p.stem for p in d.glob("*.npz") if not p.name.startswith("."))


def load_features(path, *, density: str | None = None, delta: float = 0.01) -> LabelledGrid:
    """Reads and validates one features file on its own (no ground truth needed).

    Args:
      path: a ``features/<scene>.npz`` file (released layout) or any npz with the same keys.
      density, delta: as in `load_scene`.

    Returns:
      a `LabelledGrid` named after the file stem, with rgb (W, L, H, 3), alpha (W, L, H), no boxes
      (``boxes`` is (0, 7)), no categories and no aabb.

    Raises:
      MissingFileError: the file does not exist.
      DatasetError: a missing key, a wrong shape, rank or channel count, a resolution
        mismatch, NaN/inf, a density impossible for the mode, a disagreeing or missing
        density mode; the message names the file.
    """
    fpath = Path(path)
    if not fpath.is_file():
        raise MissingFileError(f"{fpath}: features file not found")
    arrays = files.read_npz(fpath, "features file", error=DatasetError)

    missing = [k for k in ("rgbsigma", "bbox_min", "bbox_max") if k not in arrays]
    if missing:
        raise DatasetError(
            f"{fpath}: missing key(s) {', '.join(missing)}; found {', '.join(sorted(arrays)) or 'none'}"
        )
    mode = _resolve_density_mode(arrays.get("density_mode"), density, fpath)
    grid = _grid_from_rgbsigma(arrays["rgbsigma"], arrays.get("resolution"), fpath)
    try:
        frame = GridFrame(
            np.asarray(arrays["bbox_min"], np.float64), np.asarray(arrays["bbox_max"], np.float64), grid.shape[:3]
        )
    except ValueError as e:
        raise DatasetError(f"{fpath}: bbox_min/bbox_max: {e}") from e

    _check_finite(grid, f"{fpath}: key rgbsigma")
    rgb = _check_rgb(grid[..., :3], f"{fpath}: key rgbsigma")
    try:
        alpha = density_to_alpha(grid[..., 3], mode, delta=delta, source=f"{fpath}: key rgbsigma")
        if arrays.get("density_mode") is None:
            warning = check_plausible(grid[..., 3], alpha, mode, delta=delta, source=f"{fpath}: key rgbsigma")
            if warning:
                warnings.warn(warning, DensityWarning, stacklevel=2)
    except ValueError as e:
        raise DatasetError(str(e)) from e
    extras = {k: v for k, v in arrays.items() if k not in RESERVED_KEYS}
    return LabelledGrid(name=fpath.stem, rgb=rgb, alpha=alpha, boxes=np.zeros((0, BOX_DIM), np.float32),
                 frame=frame, density_mode=mode, extras=extras)


def load_scene(root, name: str, *, density: str | None = None, delta: float = 0.01) -> LabelledGrid:
    """Reads and validates one scene of the released layout.

    Args:
      root: dataset directory.
      name: scene name.
      density: convention of the stored density channel (one of `DENSITY_MODES`). None
        uses the ``density_mode`` recorded in the file; the released data records none,
        so there the mode is required. Given and recorded modes must agree.
      delta: step length for density mode ``"sigma"``.

    Returns:
      a `LabelledGrid` with rgb (W, L, H, 3), alpha (W, L, H) and boxes (N, 7) in voxels.

    Raises:
      MissingFileError: no features or obb file.
      DatasetError: a missing key, a wrong shape, rank or channel count, a resolution
        mismatch, NaN/inf, a density impossible for the mode, a disagreeing or missing
        density mode, malformed boxes (shape, negative sizes, centres outside the grid),
        or aabb/labels files inconsistent with the boxes; the message names the file.
    """
    check_scene_name(name)
    fpath = features_path(root, name)
    if not fpath.is_file():
        raise MissingFileError(f"{fpath}: features file not found (scene {name!r})")
    scene = load_features(fpath, density=density, delta=delta)
    boxes, categories = load_ground_truth(root, name, scene.resolution)
    aabb = _load_npy(aabb_path(root, name), required=False)
    if aabb is not None:
        aabb = _check_aabb(aabb, len(boxes), aabb_path(root, name))
    return dataclasses.replace(scene, name=name, boxes=boxes, categories=categories, aabb=aabb)


def load_ground_truth(root, name: str, resolution) -> tuple[np.ndarray, list[str] | None]:
    """The checked (N, 7) voxel boxes of a scene (``obb/``) and its categories (``labels/``,
    None without a file), for a grid of ``resolution``; the features file is not read."""
    obb_file = obb_path(root, name)
    boxes = _check_boxes(_load_npy(obb_file, required=True), resolution, str(obb_file))
    return boxes, _load_labels(labels_path(root, name), len(boxes))


def _resolve_density_mode(recorded, requested: str | None, fpath: Path) -> str:
    if recorded is not None:
        recorded = np.asarray(recorded)
        if recorded.shape != () or recorded.dtype.kind not in "US":
            raise DatasetError(f"{fpath}: key density_mode must be a scalar string, found {recorded!r}")
        recorded = recorded.item()
        recorded = recorded.decode() if isinstance(recorded, bytes) else recorded
        if recorded not in DENSITY_MODES:
            raise DatasetError(
                f"{fpath}: key density_mode records unknown mode {recorded!r}; expected one of "
                f"{', '.join(DENSITY_MODES)}"
            )
    if requested is not None:
        try:
            check_density_mode(requested, str(fpath))
        except ValueError as e:
            raise DatasetError(str(e)) from e
    if recorded is None and requested is None:
        raise DatasetError(
            f"{fpath}: the density convention is required (the file records no density_mode): "
            f"pass one of {', '.join(DENSITY_MODES)} (3D-FRONT: ngp_exp, Hypersim: alpha, ScanNet: relu)"
        )
    if recorded is not None and requested is not None and recorded != requested:
        raise DatasetError(
            f"{fpath}: density mode {requested!r} was requested but the file records {recorded!r}"
        )
    return requested if requested is not None else recorded


def _grid_from_rgbsigma(rgbsigma: np.ndarray, resolution, fpath: Path) -> np.ndarray:
    """(W, L, H, 4) or flat z-major (W*L*H, 4), any float or uint8 -> (W, L, H, 4) float32."""
    if rgbsigma.dtype == np.uint8:
        grid = rgbsigma.astype(np.float32) / 255.0
    elif np.issubdtype(rgbsigma.dtype, np.floating):
        grid = rgbsigma.astype(np.float32, copy=False)
    else:
        raise DatasetError(f"{fpath}: key rgbsigma must be float or uint8, found dtype {rgbsigma.dtype}")
    if grid.ndim not in (2, 4) or grid.shape[-1] != 4:
        raise DatasetError(
            f"{fpath}: key rgbsigma must be (W, L, H, 4) or flat (W*L*H, 4) with channels "
            f"R, G, B, density; found shape {grid.shape}"
        )
    res = None
    if resolution is not None:
        res = np.asarray(resolution).reshape(-1)
        if res.shape != (3,) or not np.issubdtype(res.dtype, np.number) or (res < 1).any():
            raise DatasetError(f"{fpath}: key resolution must be 3 positive integers, found {resolution!r}")
        if not np.array_equal(res, np.round(res)):
            raise DatasetError(f"{fpath}: key resolution must be integers, found {res}")
        res = tuple(int(v) for v in res)
    if grid.ndim == 4:
        if res is not None and tuple(grid.shape[:3]) != res:
            raise DatasetError(
                f"{fpath}: resolution mismatch: key resolution is {res} but rgbsigma has shape {grid.shape}"
            )
        return grid
    if res is None:
        raise DatasetError(f"{fpath}: flat rgbsigma {grid.shape} needs key resolution to reshape it")
    w, l, h = res
    if grid.shape[0] != w * l * h:
        raise DatasetError(
            f"{fpath}: resolution mismatch: flat rgbsigma has {grid.shape[0]} rows but resolution "
            f"{res} needs {w * l * h}"
        )
    # z-major: the row index is ((z * L) + y) * W + x.
    return np.ascontiguousarray(grid.reshape(h, l, w, 4).transpose(2, 1, 0, 3))


def _check_finite(grid: np.ndarray, where: str) -> None:
    finite = np.isfinite(grid)
    if not finite.all():
        bad = np.argwhere(~finite)[0]
        raise DatasetError(
            f"{where}: {int((~finite).sum())} non-finite (NaN/inf) values, "
            f"first at index {tuple(int(i) for i in bad)}"
        )


def _check_rgb(rgb: np.ndarray, where: str) -> np.ndarray:
    if rgb.size and (rgb.min() < -RGB_TOLERANCE or rgb.max() > 1 + RGB_TOLERANCE):
        raise DatasetError(
            f"{where}: RGB channels must lie in [0, 1], found range [{rgb.min():.6g}, {rgb.max():.6g}]"
        )
    return np.clip(rgb, 0.0, 1.0).astype(np.float32)


def _load_npy(path: Path, required: bool) -> np.ndarray | None:
    if not path.is_file():
        if required:
            raise MissingFileError(f"{path}: box file not found")
        return None
    return files.read_npy(path, "box file", error=DatasetError)


def _check_boxes(boxes, resolution, where: str) -> np.ndarray:
    """(N, 7) voxel boxes with finite values, sizes >= 0 and centres inside [0, res]."""
    arr = np.asarray(boxes)
    if arr.size == 0:
        return np.zeros((0, BOX_DIM), np.float32)
    if arr.ndim != 2 or arr.shape[1] != BOX_DIM:
        raise DatasetError(
            f"{where}: boxes must be (N, 7) = x, y, z, w, l, h, theta; found shape {arr.shape}"
        )
    try:
        arr = validate_boxes(arr, name=where).astype(np.float32)
    except ValueError as e:
        raise DatasetError(str(e)) from e
    res = np.asarray(resolution, np.float64)
    centres = arr[:, :3].astype(np.float64)
    outside = ((centres < -CENTRE_TOLERANCE_VOXELS) | (centres > res + CENTRE_TOLERANCE_VOXELS)).any(axis=1)
    if outside.any():
        i = int(np.argmax(outside))
        raise DatasetError(
            f"{where}: box {i} centre {centres[i].tolist()} lies outside the grid "
            f"[0, {res.astype(int).tolist()}] "
            "(boxes must be in voxel units, not metres)"
        )
    return arr


def _check_aabb(aabb: np.ndarray, n_boxes: int, path: Path) -> np.ndarray:
    if aabb.size == 0:
        aabb = aabb.reshape(0, AABB_DIM)
    if aabb.ndim != 2 or aabb.shape[1] != AABB_DIM:
        raise DatasetError(
            f"{path}: aabb must be (N, 6) = xmin, ymin, zmin, xmax, ymax, zmax; found {aabb.shape}"
        )
    if len(aabb) != n_boxes:
        raise DatasetError(f"{path}: {len(aabb)} aabb boxes but {n_boxes} obb boxes")
    try:
        return validate_boxes(aabb, name=str(path), dim=AABB_DIM).astype(np.float32)
    except ValueError as e:
        raise DatasetError(str(e)) from e


def _load_labels(path: Path, n_boxes: int) -> list[str] | None:
    if not path.is_file():
        return None
    labels = files.read_json(path, "labels file", error=DatasetError)
    if not isinstance(labels, list) or not all(isinstance(c, str) for c in labels):
        raise DatasetError(f"{path}: labels must be a JSON list of category names")
    if len(labels) != n_boxes:
        raise DatasetError(f"{path}: {len(labels)} labels but {n_boxes} boxes")
    return labels
