"""Posed images from a transforms.json, and the rays of their pixels.

The file follows the instant-ngp / nerfstudio convention:

* intrinsics at the top level or per frame: ``fl_x`` / ``fl_y`` / ``cx`` / ``cy`` (pixels),
  or ``camera_angle_x`` (and optionally ``camera_angle_y``, radians) with the principal
  point at the image centre; ``w`` / ``h`` (pixels, else taken from the images);
* ``frames[]``: ``file_path`` (relative to the json's folder, with or without extension),
  ``transform_matrix`` (4x4 or 3x4 camera-to-world, OpenGL axes: x right, y up, the camera
  looks along -z), optionally ``depth_file_path`` (a .npy of metres, or a 16-bit PNG of
  ``depth_unit_scale_factor`` metres per unit, 1e-3 by default). Depth is z-depth along
  the camera axis unless the file says ``"depth_type": "ray"`` (distance along the ray);
* the lens (`nerfrpn_jax.nerf.camera_models` owns these keys): ``camera_model`` "PINHOLE",
  "OPENCV" or "OPENCV_FISHEYE" with ``k1 k2 k3 k4 p1 p2``, at the top level or per frame
  (nerfstudio, COLMAP converters), or instant-ngp's non-zero ``k1 ..`` with ``is_fisheye``;
  rays of distorted cameras are undistorted exactly (float64 Newton), an unsupported model is
  an error;
* ``applied_transform`` (nerfstudio): the 3x4 (or 4x4) map from the original (COLMAP) frame to
  the file's frame. The poses are already in the file's frame, so it changes no ray; it is
  checked (finite, rigid) and kept in `Capture.applied_transform`;
* ``scale``, ``offset``, ``aabb_scale``, ``aabb`` (instant-ngp's dataset frame): read by
  `nerfrpn_jax.nerf.ngp_snapshot.ngp_frame_from_transforms` into `Capture.ngp_frame`;
* the scene box, world metres: ``bbox_min`` / ``bbox_max`` (our generator) or
  ``aabb`` = [[xmin, ymin, zmin], [xmax, ymax, zmax]]. Without one, the box of the camera
  centres enlarged by `CAMERA_BOX_MARGIN` of its diagonal is used (and reported as such).

A scene folder holds ``transforms.json`` or instead ``transforms_train.json`` (+ optional
``transforms_test.json`` whose frames become the held-out views). In a single
``transforms.json``, frames whose file_path is listed in ``test_filenames`` (nerfstudio's
key, written by our generator) are held out; without that key every n-th frame is.

World frame = the file's frame (metres by convention, z up for our generator). Pixel
``(row v, column u)`` has its ray through ``(u + 0.5, v + 0.5)``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Optional

import numpy as np

from nerfrpn_jax.nerf import camera_models

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")
CAMERA_BOX_MARGIN = 0.1
DEFAULT_DEPTH_UNIT = 1e-3  # metres per unit of an integer depth PNG (nerfstudio's default)


@dataclasses.dataclass
class Cameras:
    """Cameras, all of one image size, each with its lens (`camera_models`).

    Attributes:
      c2w: (N, 4, 4) float64 camera-to-world, OpenGL axes.
      fx, fy, cx, cy: (N,) float64 focal lengths and principal point, pixels.
      width, height: image size in pixels.
      names: (N,) the frames' file paths as written in the json.
      models: (N,) lens model names (`camera_models.MODELS`); None: all PINHOLE.
      distortion: (N, 6) float64 coefficients k1 k2 k3 k4 p1 p2; None: all zero.
    """

    c2w: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    width: int
    height: int
    names: list
    models: Optional[list] = None
    distortion: Optional[np.ndarray] = None

    def __post_init__(self):
        n = len(self.c2w)
        if self.models is None:
            self.models = [camera_models.PINHOLE] * n
        self.models = [str(m) for m in self.models]
        if self.distortion is None:
            self.distortion = np.zeros((n, len(camera_models.COEFF_KEYS)))
        self.distortion = np.asarray(self.distortion, np.float64).reshape(n, len(camera_models.COEFF_KEYS))
        if len(self.models) != n:
            raise ValueError(f"Cameras: {len(self.models)} lens models for {n} cameras")

    def __len__(self) -> int:
        return len(self.c2w)

    @property
    def centres(self) -> np.ndarray:
        """(N, 3) camera positions, world metres."""
        return self.c2w[:, :3, 3]

    @property
    def forward(self) -> np.ndarray:
        """(N, 3) unit viewing directions (the camera's -z axis), world frame."""
        f = -self.c2w[:, :3, 2]
        return f / np.linalg.norm(f, axis=1, keepdims=True)

    def subset(self, idx) -> "Cameras":
        idx = np.asarray(idx)
        return Cameras(
            self.c2w[idx], self.fx[idx], self.fy[idx], self.cx[idx], self.cy[idx],
            self.width, self.height, [self.names[i] for i in idx],
            [self.models[i] for i in idx], self.distortion[idx],
        )

    def to_dict(self) -> dict:
        return {
            "c2w": self.c2w.tolist(), "fx": self.fx.tolist(), "fy": self.fy.tolist(),
            "cx": self.cx.tolist(), "cy": self.cy.tolist(), "width": self.width,
            "height": self.height, "names": list(self.names), "models": list(self.models),
            "distortion": self.distortion.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Cameras":
        return cls(
            np.asarray(d["c2w"], np.float64), np.asarray(d["fx"], np.float64),
            np.asarray(d["fy"], np.float64), np.asarray(d["cx"], np.float64),
            np.asarray(d["cy"], np.float64), int(d["width"]), int(d["height"]), list(d["names"]),
            d.get("models"), d.get("distortion"),
        )


@dataclasses.dataclass
class PosedImages:
    """Images with their cameras.

    Attributes:
      cameras: N cameras.
      rgb: (N, H, W, 3) float32 in [0, 1].
      alpha: (N, H, W) float32 in [0, 1] when the images had an alpha channel, else None.
      depth: (N, H, W) float32 distance along each pixel's unit ray (metres), 0 where
        unknown; None without depth files.
    """

    cameras: Cameras
    rgb: np.ndarray
    alpha: Optional[np.ndarray]
    depth: Optional[np.ndarray]


@dataclasses.dataclass
class Capture:
    """A posed image set read from a scene folder: training views, held-out views, the world
    box, and the frame keys of the json.

    Attributes:
      train, test: posed images (``test`` may have zero frames).
      bbox_min, bbox_max: (3,) world box in metres.
      bbox_source: where the box came from ("bbox_min/bbox_max", "aabb" or "cameras").
      path: the json(s) read.
      all_cameras: every frame's camera in file order (train file, then test file).
      test_indices: (M,) positions of the held-out frames in ``all_cameras``.
      applied_transform: (4, 4) float64 map from the original (e.g. COLMAP) frame to the
        json's (world) frame, nerfstudio's ``applied_transform``; None when absent.
      ngp_frame: the `FieldFrame` instant-ngp would place this capture in (its ``scale``,
        ``offset``, ``aabb_scale``, ``aabb`` keys and defaults), see
        `nerfrpn_jax.nerf.ngp_snapshot.ngp_frame_from_transforms`.
      ngp_frame_keys: which of those keys the json sets (empty: instant-ngp's defaults).
    """

    train: PosedImages
    test: PosedImages
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    bbox_source: str
    path: str
    all_cameras: Cameras
    test_indices: np.ndarray
    applied_transform: Optional[np.ndarray]
    ngp_frame: object
    ngp_frame_keys: tuple


def _fail(path: str, where: str, message: str):
    raise ValueError(f"{path}: {where}: {message}")


def _load_json(path: str) -> dict:
    try:
        with open(path) as f:
            meta = json.load(f)
    except OSError as e:
        raise ValueError(f"{path}: cannot read ({e.strerror})") from e
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{path}: missing or empty 'frames' list")
    return meta


def _resolve_image(folder: str, file_path: str) -> Optional[str]:
    candidate = os.path.join(folder, file_path)
    if os.path.splitext(file_path)[1] and os.path.isfile(candidate):
        return candidate
    for ext in IMAGE_EXTENSIONS:
        if os.path.isfile(candidate + ext):
            return candidate + ext
    return candidate if os.path.isfile(candidate) else None


def _read_image(path: str, where: str, json_path: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()
            if im.mode in ("I;16", "I;16B", "I", "F"):
                _fail(json_path, where, f"{path} is a single-channel {im.mode} image, expected RGB")
            im = im.convert("RGBA") if im.mode in ("RGBA", "LA", "P") else im.convert("RGB")
            arr = np.asarray(im)
    except (OSError, UnidentifiedImageError) as e:
        _fail(json_path, where, f"cannot read image {path} ({e})")
    return arr


def _read_depth(path: str, unit: float, where: str, json_path: str) -> np.ndarray:
    if path.endswith(".npy"):
        try:
            depth = np.load(path)
        except (OSError, ValueError) as e:
            _fail(json_path, where, f"cannot read depth {path} ({e})")
        depth = np.asarray(depth, np.float64)
    else:
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as im:
                depth = np.asarray(im, np.float64) * unit
        except (OSError, UnidentifiedImageError) as e:
            _fail(json_path, where, f"cannot read depth {path} ({e})")
    if depth.ndim == 3:
        depth = depth[..., 0]
    if not np.isfinite(depth).all() or (depth < 0).any():
        _fail(json_path, where, f"depth {path} has negative or non-finite values")
    return depth


def _intrinsics(meta: dict, frame: dict, width: int, height: int, where: str, json_path: str):
    def get(key):
        return frame.get(key, meta.get(key))

    fx, fy = get("fl_x"), get("fl_y")
    if fx is None and get("camera_angle_x") is not None:
        fx = 0.5 * width / math.tan(0.5 * float(get("camera_angle_x")))
    if fy is None and get("camera_angle_y") is not None:
        fy = 0.5 * height / math.tan(0.5 * float(get("camera_angle_y")))
    if fx is None and fy is None:
        _fail(json_path, where, "no focal length (need fl_x/fl_y or camera_angle_x)")
    fx = float(fx if fx is not None else fy)
    fy = float(fy if fy is not None else fx)
    cx = float(get("cx")) if get("cx") is not None else width / 2.0
    cy = float(get("cy")) if get("cy") is not None else height / 2.0
    values = (fx, fy, cx, cy)
    if not all(math.isfinite(v) for v in values) or fx <= 0 or fy <= 0:
        _fail(json_path, where, f"invalid intrinsics fx, fy, cx, cy = {values}")
    return values


def _pose(frame: dict, where: str, json_path: str) -> np.ndarray:
    if "transform_matrix" not in frame:
        _fail(json_path, where, "missing 'transform_matrix'")
    try:
        m = np.asarray(frame["transform_matrix"], np.float64)
    except (TypeError, ValueError):
        _fail(json_path, where, "transform_matrix is not a numeric matrix")
    if m.shape not in ((4, 4), (3, 4)):
        _fail(json_path, where, f"transform_matrix must be 4x4 or 3x4, found shape {m.shape}")
    if not np.isfinite(m).all():
        _fail(json_path, where, "transform_matrix has non-finite values")
    pose = np.eye(4)
    pose[:3] = m[:3]
    if abs(np.linalg.det(pose[:3, :3])) < 1e-8:
        _fail(json_path, where, "transform_matrix rotation is singular")
    return pose


def read_posed_images(json_path: str, with_depth: bool = True) -> tuple[PosedImages, dict]:
    """Reads one transforms json and all of its images.

    Returns:
      (posed images, the json's top-level dict).

    Raises:
      ValueError: unreadable json, no frames, a frame without file_path/transform_matrix,
        a missing or unreadable image, non-finite poses, invalid intrinsics, or images of
        different sizes, each naming the frame (index and file_path).
    """
    meta = _load_json(json_path)
    folder = os.path.dirname(os.path.abspath(json_path))
    depth_unit = float(meta.get("depth_unit_scale_factor", DEFAULT_DEPTH_UNIT))
    ray_depth = meta.get("depth_type", "z") == "ray"
    images, poses, intrinsics, names, depths, models, distortion = [], [], [], [], [], [], []
    size = None
    for i, frame in enumerate(meta["frames"]):
        if not isinstance(frame, dict) or "file_path" not in frame:
            _fail(json_path, f"frame {i}", "missing 'file_path'")
        where = f"frame {i} ({frame['file_path']})"
        pose = _pose(frame, where, json_path)
        image_path = _resolve_image(folder, str(frame["file_path"]))
        if image_path is None:
            _fail(json_path, where, "image file not found")
        image = _read_image(image_path, where, json_path)
        h, w = image.shape[:2]
        expected = (int(frame.get("w", meta.get("w", w))), int(frame.get("h", meta.get("h", h))))
        if (w, h) != expected:
            _fail(json_path, where, f"image is {w}x{h}, the json says {expected[0]}x{expected[1]}")
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            _fail(json_path, where, f"image is {w}x{h}, earlier frames are {size[0]}x{size[1]}")
        intrinsics.append(_intrinsics(meta, frame, w, h, where, json_path))
        model, coeffs = camera_models.read_lens(meta, frame, f"{json_path}: {where}")
        models.append(model)
        distortion.append(coeffs)
        poses.append(pose)
        images.append(image)
        names.append(str(frame["file_path"]))
        depth_file = frame.get("depth_file_path")
        if with_depth and depth_file is not None:
            depth_path = os.path.join(folder, str(depth_file))
            depth = _read_depth(depth_path, depth_unit, where, json_path)
            if depth.shape != (h, w):
                _fail(json_path, where, f"depth is {depth.shape}, image is {(h, w)}")
            depths.append(depth)
        elif depths:
            _fail(json_path, where, "has no depth_file_path while earlier frames do")
    if depths and len(depths) != len(images):
        _fail(json_path, "frame 0", "has no depth_file_path while later frames do")
    intr = np.asarray(intrinsics, np.float64)
    cameras = Cameras(
        np.stack(poses), intr[:, 0], intr[:, 1], intr[:, 2], intr[:, 3], size[0], size[1], names,
        models, np.stack(distortion),
    )
    for i in range(len(cameras)):  # a lens that cannot be inverted fails here, naming the frame
        try:
            _camera_directions(cameras, i)
        except camera_models.LensError as e:
            raise camera_models.LensError(f"{json_path}: {e}") from None
    stack = np.stack(images)
    rgb = stack[..., :3].astype(np.float32) / 255.0
    alpha = stack[..., 3].astype(np.float32) / 255.0 if stack.shape[-1] == 4 else None
    depth = None
    if depths:
        depth = np.stack(depths).astype(np.float64)
        if not ray_depth:  # z-depth -> distance along the unit ray
            depth = depth * _ray_length_per_z(cameras)
        depth = depth.astype(np.float32)
    return PosedImages(cameras, rgb, alpha, depth), meta


def _ray_length_per_z(cameras: Cameras) -> np.ndarray:
    """(N, H, W) ray length per unit z-depth, ``1 / |cos|`` of each pixel's ray to the axis."""
    return np.stack([1.0 / np.abs(_camera_directions(cameras, i)[..., 2]) for i in range(len(cameras))])


def _camera_directions(cameras: Cameras, i: int) -> np.ndarray:
    """(H, W, 3) float64 unit directions of camera i's pixel centres, camera frame (OpenGL)."""
    return camera_models.pixel_directions(
        cameras.models[i], cameras.distortion[i], cameras.fx[i], cameras.fy[i], cameras.cx[i],
        cameras.cy[i], cameras.width, cameras.height, where=f"camera {i} ({cameras.names[i]})",
    )


def scene_box(meta: dict, cameras: Cameras, json_path: str) -> tuple[np.ndarray, np.ndarray, str]:
    """World box (metres) of a scene: the json's aabb keys, else the camera centres' box."""
    if "bbox_min" in meta or "bbox_max" in meta:
        lo, hi, source = meta.get("bbox_min"), meta.get("bbox_max"), "bbox_min/bbox_max"
    elif "aabb" in meta:
        aabb = np.asarray(meta["aabb"], np.float64)
        if aabb.shape != (2, 3):
            raise ValueError(f"{json_path}: 'aabb' must be [[3 mins], [3 maxs]], found {aabb.shape}")
        lo, hi, source = aabb[0], aabb[1], "aabb"
    else:
        c = cameras.centres
        lo, hi = c.min(0), c.max(0)
        pad = CAMERA_BOX_MARGIN * max(float(np.linalg.norm(hi - lo)), 1e-3)
        return lo - pad, hi + pad, "cameras"
    try:
        lo, hi = np.asarray(lo, np.float64).reshape(3), np.asarray(hi, np.float64).reshape(3)
    except (TypeError, ValueError):
        raise ValueError(f"{json_path}: {source} must be two lists of 3 numbers") from None
    if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (hi > lo).all()):
        raise ValueError(f"{json_path}: {source} must be finite with min < max, found {lo}, {hi}")
    return lo, hi, source


def read_scene(scene_dir: str, holdout_every: int = 8, with_depth: bool = True) -> Capture:
    """Reads a scene folder (see the module docstring).

    With a single ``transforms.json``, the frames listed in its ``test_filenames`` are held
    out; without that key every ``holdout_every``-th frame (starting at frame
    ``holdout_every // 2``) is, and 0 holds out nothing.
    """
    single = os.path.join(scene_dir, "transforms.json")
    train_json = os.path.join(scene_dir, "transforms_train.json")
    if os.path.isfile(single):
        posed, meta = read_posed_images(single, with_depth)
        n = len(posed.cameras)
        mask = np.zeros(n, bool)
        if "test_filenames" in meta:
            listed = set(map(str, meta["test_filenames"]))
            mask[:] = [name in listed for name in posed.cameras.names]
        elif holdout_every and n > 1:
            mask[holdout_every // 2 :: holdout_every] = True
        train, test = _split(posed, ~mask), _split(posed, mask)
        path = single
        all_cameras, test_indices = posed.cameras, np.flatnonzero(mask)
    elif os.path.isfile(train_json):
        train, meta = read_posed_images(train_json, with_depth)
        test_json = os.path.join(scene_dir, "transforms_test.json")
        if os.path.isfile(test_json):
            test, _ = read_posed_images(test_json, with_depth)
            if (test.cameras.width, test.cameras.height) != (train.cameras.width, train.cameras.height):
                raise ValueError(f"{test_json}: image size differs from {train_json}")
        else:
            test = _split(train, np.zeros(len(train.cameras), bool))
        path = train_json
        n_train = len(train.cameras)
        all_cameras = _concat_cameras(train.cameras, test.cameras)
        test_indices = np.arange(n_train, n_train + len(test.cameras))
    else:
        raise ValueError(f"{scene_dir}: no transforms.json or transforms_train.json")
    from nerfrpn_jax.nerf import ngp_snapshot

    lo, hi, source = scene_box(meta, train.cameras, path)
    applied = read_applied_transform(meta, path)
    frame, keys = ngp_snapshot.ngp_frame_from_transforms(meta, path)
    return Capture(train, test, lo, hi, source, path, all_cameras, test_indices, applied, frame, keys)


def read_applied_transform(meta: dict, json_path: str) -> Optional[np.ndarray]:
    """nerfstudio's ``applied_transform`` as a (4, 4) float64 matrix, or None when absent.

    Raises:
      ValueError: not 3x4 / 4x4, non-finite, a 4x4 whose last row is not (0, 0, 0, 1), or a
        rotation part that is not orthonormal with determinant +1 (to 1e-4).
    """
    if "applied_transform" not in meta:
        return None
    try:
        m = np.asarray(meta["applied_transform"], np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{json_path}: applied_transform is not a numeric matrix") from None
    if m.shape not in ((3, 4), (4, 4)) or not np.isfinite(m).all():
        raise ValueError(
            f"{json_path}: applied_transform must be a finite 3x4 or 4x4 matrix, found shape {m.shape}"
        )
    if m.shape == (4, 4) and not np.allclose(m[3], [0, 0, 0, 1]):
        raise ValueError(
            f"{json_path}: applied_transform last row must be (0, 0, 0, 1), found {m[3].tolist()}"
        )
    r = m[:3, :3]
    if not (np.allclose(r @ r.T, np.eye(3), atol=1e-4) and np.linalg.det(r) > 0):
        raise ValueError(f"{json_path}: applied_transform rotation is not a rotation (R R^T = I, det +1)")
    out = np.eye(4)
    out[:3] = m[:3]
    return out


def _concat_cameras(a: Cameras, b: Cameras) -> Cameras:
    if len(b) == 0:
        return a
    return Cameras(
        np.concatenate([a.c2w, b.c2w]), np.concatenate([a.fx, b.fx]), np.concatenate([a.fy, b.fy]),
        np.concatenate([a.cx, b.cx]), np.concatenate([a.cy, b.cy]), a.width, a.height,
        list(a.names) + list(b.names), list(a.models) + list(b.models),
        np.concatenate([a.distortion, b.distortion]),
    )


def _split(posed: PosedImages, mask: np.ndarray) -> PosedImages:
    idx = np.flatnonzero(mask)
    pick = lambda a: None if a is None else a[idx]  # noqa: E731
    return PosedImages(posed.cameras.subset(idx), posed.rgb[idx], pick(posed.alpha), pick(posed.depth))


def camera_rays(cameras: Cameras, index: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Origins and unit directions of every pixel, world frame.

    Args:
      cameras: the cameras.
      index: one camera, or None for all.

    Returns:
      origins, directions: float32 (N, H, W, 3) (or (H, W, 3) for one camera).
    """
    cams = cameras if index is None else cameras.subset([index])
    d_cam = np.stack([_camera_directions(cams, i) for i in range(len(cams))])  # (N, H, W, 3)
    d = np.einsum("nij,nhwj->nhwi", cams.c2w[:, :3, :3], d_cam)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.broadcast_to(cams.c2w[:, None, None, :3, 3], d.shape)
    o, d = o.astype(np.float32), d.astype(np.float32)
    return (o[0], d[0]) if index is not None else (o, d)
