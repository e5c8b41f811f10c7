"""A tiny scene for the viewer tests: a floor and two blocks in the released layout, their
ground truth, a proposals.json of two boxes, a NeRF run's cameras.json; and an independent
pinhole projection (three.js conventions) to find where boxes land on the screen."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from nerfrpn_jax.boxes import GridFrame
from nerfrpn_jax.data.layout import save_scene
from nerfrpn_jax.detect.proposals import Proposals, save_proposals

SHAPE = (24, 20, 10)  # voxels
BBOX_MIN = (-1.2, -1.0, 0.0)  # metres; voxel size 0.1 m
BBOX_MAX = (1.2, 1.0, 1.0)
# Ground truth in voxels: x, y, z, w, l, h, theta.
GT_VOXEL = np.array([[6.0, 6.0, 3.0, 6.0, 4.0, 4.0, 0.0],
                     [17.0, 13.0, 2.5, 4.0, 4.0, 3.0, 0.5]], np.float32)
CATEGORIES = ["table", "cabinet"]
PROPOSALS_VOXEL = np.array([[6.5, 6.0, 3.0, 6.0, 4.0, 4.0, 0.1],
                            [17.0, 13.5, 2.5, 3.0, 3.0, 3.0, 0.5]], np.float32)
PROPOSAL_SCORES = np.array([0.9, 0.3], np.float32)


def frame() -> GridFrame:
    return GridFrame(BBOX_MIN, BBOX_MAX, SHAPE)


def make_scene(root: Path) -> dict:
    """Writes the scene under ``root``; returns its paths: features, proposals, run."""
    rgbsigma = np.zeros(SHAPE + (4,), np.float32)
    rgbsigma[..., :3] = 0.5
    rgbsigma[:, :, 0, 3] = 1.0  # floor
    rgbsigma[4:9, 5:8, 1:5, 3] = 0.9  # under box 0
    rgbsigma[16:19, 12:15, 1:4, 3] = 0.8  # under box 1
    rgbsigma[2:4, 2:4, 1:3, 3] = 0.3  # faint voxels, hidden at threshold 0.5
    rgbsigma[2:4, 2:4, 1:3, :3] = (0.2, 0.3, 0.9)
    features = save_scene(root / "data", "room", rgbsigma, BBOX_MIN, BBOX_MAX, GT_VOXEL, density="alpha",
                          categories=CATEGORIES)
    save_proposals(root / "det", Proposals(PROPOSALS_VOXEL, PROPOSAL_SCORES, frame(), "model", "test score"),
                   name="room")
    run = root / "run"
    run.mkdir()
    c2w = np.eye(4)
    c2w[:3, 3] = (0.0, -2.5, 0.6)  # looking along +y (OpenGL: -z is forward)
    c2w[:3, :3] = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # columns: x right, y up, z back
    cams = {"fx": [40.0], "fy": [40.0], "cx": [32.0], "cy": [24.0], "width": 64, "height": 48}
    (run / "cameras.json").write_text(json.dumps({
        "train": {"c2w": [c2w.tolist()], "names": ["a.png"], **cams},
        "test": {"c2w": [c2w.tolist()], "names": ["b.png"], **cams},
    }))
    return {"features": features, "proposals": root / "det" / "proposals.json", "run": run}


def project(points, camera, rect) -> np.ndarray:
    """(N, 3) world points -> (N, 2) pixel (u right, v down) of a three.js PerspectiveCamera at
    ``camera.position`` looking at ``camera.look_at`` with ``camera.up``, vertical fov
    ``camera.fov_y``, drawn into the canvas rectangle ``rect`` = (x, y, width, height)."""
    eye, target, up = (np.asarray(v, np.float64) for v in (camera.position, camera.look_at, camera.up))
    z = eye - target
    z /= np.linalg.norm(z)
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rel = np.asarray(points, np.float64) - eye
    cam = np.stack([rel @ x, rel @ y, rel @ z], axis=-1)
    f = 1.0 / np.tan(camera.fov_y / 2)
    aspect = rect[2] / rect[3]
    ndc_x = f / aspect * cam[:, 0] / -cam[:, 2]
    ndc_y = f * cam[:, 1] / -cam[:, 2]
    return np.stack([rect[0] + (ndc_x + 1) / 2 * rect[2], rect[1] + (1 - ndc_y) / 2 * rect[3]], axis=-1)


def hull_mask(pixels, shape, dilate: int = 0) -> np.ndarray:
    """(H, W) bool: inside the convex hull of ``pixels`` (N, 2), grown by ``dilate`` pixels."""
    from PIL import Image, ImageDraw
    from scipy.ndimage import binary_dilation
    from scipy.spatial import ConvexHull

    hull = pixels[ConvexHull(pixels).vertices]
    image = Image.new("L", (shape[1], shape[0]), 0)
    ImageDraw.Draw(image).polygon([tuple(p) for p in hull], fill=1, outline=1)
    mask = np.asarray(image, bool)
    return binary_dilation(mask, iterations=dilate) if dilate else mask
