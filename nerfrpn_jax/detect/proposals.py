"""`Proposals`: what a detection method returns for one grid, and how it is written to disk.

Boxes follow `nerfrpn_jax.boxes` (x, y, z, w, l, h, theta): centre, full sizes along the
box's local axes, yaw about +z counter-clockwise. ``boxes`` are in VOXELS of the input grid
(voxel i covers [i, i + 1)); `Proposals.boxes_world` gives the same boxes in metres of the
world frame through the grid's `GridFrame`.

Files written by `save_proposals` (each atomically, through `nerfrpn_jax.files`):

* ``proposals.json``: method, score kind, grid frame (bbox_min / bbox_max in metres,
  resolution, voxel size), timings, extra info, and per proposal its rank, score, voxel
  box and world box;
* ``proposals.npz``: ``boxes_voxel`` (N, 7) float32, ``boxes_world`` (N, 7) float32 (NaN
  when the grid's x and y voxel sizes differ, so yawed boxes have no world form),
  ``scores`` (N,), ``bbox_min``, ``bbox_max`` (3,) float64 metres, ``resolution`` (3,)
  int64, ``method`` (str).

Two-stage detections also carry per box its ``category`` name and ``category_score`` and the
RPN score of the RoI it came from (``rpn_score``; ``score`` is then the second stage's object
probability): in each proposal of the JSON and as ``categories`` (N,) str, ``category_scores``
and ``rpn_scores`` (N,) float32 in the npz.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.boxes import BOX_DIM, GridFrame

JSON_FILE = "proposals.json"
NPZ_FILE = "proposals.npz"


@dataclasses.dataclass
class Heatmap:
    """A top-down (BEV) map over the grid: per cell the max over z of a per-location score.

    Attributes:
      values: (W_c, L_c) float32.
      cell_voxels: side of one cell in voxels of the input grid (e.g. the level-0 stride
        over the resampling factor); the map covers [0, W_c * cell) x [0, L_c * cell).
      kind: what the values are, for the picture's title.
    """

    values: np.ndarray
    cell_voxels: float
    kind: str


@dataclasses.dataclass
class Proposals:
    """Scored oriented proposals of one grid, by descending score.

    Attributes:
      boxes: (N, 7) float32 in voxels of the input grid.
      scores: (N,) float32, descending.
      frame: the input grid's world <-> voxel map.
      method: "model" or "threshold".
      score_kind: what a score means (e.g. "sqrt(sigmoid(cls) * sigmoid(centerness))" or
        "mass: sum of alpha over the component (voxels)").
      heatmap: the top-down score map, or None.
      timings: seconds per stage (e.g. "sampling", "backbone_head", "postprocess").
      info: JSON-serialisable facts about the run (checkpoint, resampling, options).
      categories: (N,) category names (two-stage models with categories), or None.
      category_scores: (N,) float32 probabilities of those categories, or None.
      rpn_scores: (N,) float32 RPN scores of the boxes' RoIs (two-stage models), or None.
    """

    boxes: np.ndarray
    scores: np.ndarray
    frame: GridFrame
    method: str
    score_kind: str
    heatmap: Heatmap | None = None
    timings: dict = dataclasses.field(default_factory=dict)
    info: dict = dataclasses.field(default_factory=dict)
    categories: list | None = None
    category_scores: np.ndarray | None = None
    rpn_scores: np.ndarray | None = None

    def __post_init__(self):
        self.boxes = np.asarray(self.boxes, np.float32).reshape(-1, BOX_DIM)
        self.scores = np.asarray(self.scores, np.float32).reshape(-1)
        if len(self.boxes) != len(self.scores):
            raise ValueError(f"Proposals: {len(self.boxes)} boxes but {len(self.scores)} scores")
        if self.categories is not None:
            self.categories = [str(c) for c in self.categories]
        for key in ("category_scores", "rpn_scores"):
            if getattr(self, key) is not None:
                setattr(self, key, np.asarray(getattr(self, key), np.float32).reshape(-1))
        for key in ("categories", "category_scores", "rpn_scores"):
            value = getattr(self, key)
            if value is not None and len(value) != len(self.scores):
                raise ValueError(f"Proposals: {len(value)} {key} for {len(self.scores)} boxes")

    def __len__(self) -> int:
        return len(self.scores)

    def boxes_world(self) -> np.ndarray:
        """(N, 7) float32 boxes in metres (centres and sizes scaled, theta unchanged)."""
        if len(self) == 0:
            return np.zeros((0, BOX_DIM), np.float32)
        return np.asarray(self.frame.voxel_to_world_boxes(self.boxes.astype(np.float64)), np.float32)

    def top(self, k: int) -> "Proposals":
        """The ``k`` best proposals (same frame, heatmap, timings and info)."""
        def cut(v):
            return None if v is None else v[:k]

        return dataclasses.replace(self, boxes=self.boxes[:k], scores=self.scores[:k],
                                   categories=cut(self.categories),
                                   category_scores=cut(self.category_scores), rpn_scores=cut(self.rpn_scores))

    def box_extras(self, i: int) -> dict:
        """The two-stage fields of box ``i`` (empty for an RPN)."""
        out = {}
        if self.categories is not None:
            out["category"] = self.categories[i]
        if self.category_scores is not None:
            out["category_score"] = float(self.category_scores[i])
        if self.rpn_scores is not None:
            out["rpn_score"] = float(self.rpn_scores[i])
        return out


def frame_dict(frame: GridFrame) -> dict:
    return {
        "bbox_min_m": list(frame.bbox_min),
        "bbox_max_m": list(frame.bbox_max),
        "resolution": list(frame.resolution),
        "voxel_size_m": frame.voxel_size.tolist(),
        "voxel_convention": "voxel = (world - bbox_min) / (bbox_max - bbox_min) * resolution; "
                            "voxel i covers [i, i+1)",
    }


def save_proposals(out_dir, proposals: Proposals, *, name: str = "",
                   extra: dict | None = None) -> dict[str, Path]:
    """Writes ``proposals.json`` and ``proposals.npz`` under ``out_dir`` (module doc).

    Returns:
      {"json": path, "npz": path}.
    """
    out_dir = Path(out_dir)
    try:
        world = proposals.boxes_world()
        world_note = "metres (grid frame)"
    except ValueError as e:  # x and y voxel sizes differ: yawed boxes have no world form
        world = np.full_like(proposals.boxes, np.nan)
        world_note = f"not available: {e}"
    record = {
        "scene": name,
        "method": proposals.method,
        "score": proposals.score_kind,
        "box_format": "x, y, z, w, l, h, theta: centre, full sizes along the box axes, yaw about +z "
                      "counter-clockwise (radians), w along (cos theta, sin theta)",
        "units": {"voxel": "voxels of the input grid", "world": world_note},
        "frame": frame_dict(proposals.frame),
        "num_proposals": len(proposals),
        "timings_s": proposals.timings,
        "info": proposals.info,
        **(extra or {}),
        "proposals": [
            {"rank": i, "score": float(s), **proposals.box_extras(i), "voxel": b.tolist(),
             "world": files.json_value(w.tolist())}
            for i, (s, b, w) in enumerate(zip(proposals.scores, proposals.boxes, world))
        ],
    }
    paths = {"json": files.write_json(out_dir / JSON_FILE, record)}
    two_stage = {k: (np.asarray(v) if k != "categories" else np.asarray(v, str))
                 for k in ("categories", "category_scores", "rpn_scores")
                 if (v := getattr(proposals, k)) is not None}
    paths["npz"] = files.save_npz(
        out_dir / NPZ_FILE,
        dict(
            **two_stage,
            boxes_voxel=proposals.boxes,
            boxes_world=world,
            scores=proposals.scores,
            bbox_min=np.asarray(proposals.frame.bbox_min, np.float64),
            bbox_max=np.asarray(proposals.frame.bbox_max, np.float64),
            resolution=np.asarray(proposals.frame.resolution, np.int64),
            method=np.array(proposals.method),
        ),
    )
    return paths
