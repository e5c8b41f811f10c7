"""Shared helpers of the detect tests: independent rasterisation of yawed solids, a room
shell, and a tiny dataset in the released layout."""

import numpy as np

from nerfrpn_jax.boxes import rotated_iou_3d
from nerfrpn_jax.data.layout import save_scene, save_split


SUPERSAMPLE = 4


def rasterise(boxes, shape):
    """(W, L, H) alpha = fraction of each voxel's sub-samples inside any box (voxel units)."""
    offsets = (np.arange(SUPERSAMPLE) + 0.5) / SUPERSAMPLE
    alpha = np.zeros(shape, np.float32)
    for x, y, z, w, l, h, theta in boxes:
        lo = np.floor([x - (w + l) / 2, y - (w + l) / 2, z - h / 2]).astype(int).clip(0)
        hi = np.minimum(np.ceil([x + (w + l) / 2, y + (w + l) / 2, z + h / 2]).astype(int), shape)
        idx = [np.arange(a, b) for a, b in zip(lo, hi)]
        pts = [(i[:, None] + offsets[None]).reshape(-1) for i in idx]
        px, py, pz = np.meshgrid(*pts, indexing="ij")
        c, s = np.cos(theta), np.sin(theta)
        u = (px - x) * c + (py - y) * s
        v = -(px - x) * s + (py - y) * c
        inside = (np.abs(u) <= w / 2) & (np.abs(v) <= l / 2) & (np.abs(pz - z) <= h / 2)
        n = [len(i) for i in idx]
        frac = inside.reshape(n[0], SUPERSAMPLE, n[1], SUPERSAMPLE, n[2], SUPERSAMPLE).mean(axis=(1, 3, 5))
        region = alpha[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        np.maximum(region, frac, out=region)
    return alpha


def room(shape=(64, 64, 32), ceiling=True):
    """Floor (2 slices), 4 walls (2 voxels thick) with a window hole, a baseboard ring that
    touches objects, and optionally a ceiling."""
    alpha = np.zeros(shape, np.float32)
    alpha[:, :, :2] = 1.0
    top = shape[2] - 2 if ceiling else shape[2] - 3
    alpha[:2, :, :top] = alpha[-2:, :, :top] = 1.0
    alpha[:, :2, :top] = alpha[:, -2:, :top] = 1.0
    alpha[:2, 20:30, 12:20] = 0.0  # a window
    if ceiling:
        alpha[:, :, -2:] = 1.0
    alpha[2, 2:-2, 2] = alpha[-3, 2:-2, 2] = alpha[2:-2, 2, 2] = alpha[2:-2, -3, 2] = 1.0  # baseboards
    return alpha



def iou_matrix(pred, gt, rows=8):
    """rotated_iou_3d on inputs padded to a fixed shape (one compilation for the module)."""
    pad = lambda b: np.concatenate([b, np.repeat(b[:1], rows - len(b), axis=0)])  # noqa: E731
    return np.asarray(rotated_iou_3d(pad(pred), pad(gt)))[: len(pred), : len(gt)]


def write_dataset(root, scenes, split=("train", "val", "test")):
    """Writes scenes [(name, alpha (W, L, H), boxes (N, 7), bbox_min, bbox_max)] with a
    grey RGB into ``root`` and a split file listing every scene under ``split[2]``; returns
    the split path."""
    for name, alpha, boxes, lo, hi in scenes:
        rgb = np.full(alpha.shape + (3,), 0.5, np.float32)
        save_scene(root, name, np.concatenate([rgb, alpha[..., None]], -1), lo, hi, boxes, density="alpha")
    names = [s[0] for s in scenes]
    return save_split(f"{root}/tiny_split.npz", [], [], names)
