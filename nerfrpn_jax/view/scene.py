"""The viser scene of `nerfrpn view`, and `show`: a running viewer from Python.

A `ViewContent` (`nerfrpn_jax.view.content`, world metres, z up) becomes

* ``/grid``: a point cloud of the occupied voxel centres in their RGB; the GUI's alpha
  slider keeps the voxels with alpha above it;
* ``/gt/NNN`` and ``/proposals/NNN``: one translucent box per box (clickable: the "Selected
  box" panel shows its numbers, in voxels and metres, and its best IoU with the other set),
  with the edges of each set in one line-segment node (``/gt_edges``, ``/proposal_edges``);
  ground truth in `GT_RGB`, proposals coloured by score (best red .. worst yellow, the
  colour map `PROPOSAL_CMAP` of `nerfrpn_jax.detect.visualize`) or in `PROPOSAL_RGB`; a score slider and a
  top-k slider choose the proposals shown; category labels when the boxes have them;
* ``/cameras/NNN``: the capture's frusta (training in `CAMERA_TRAIN_RGB`, held-out in
  `CAMERA_TEST_RGB`).

The initial camera (`default_camera`) looks at the grid's centre from above one corner;
`Viewer.camera` records it so that tests can project the boxes. `Viewer.export_html` writes
viser's standalone page of the scene (the 3D scene only: a static page has no sliders).
"""

from __future__ import annotations

import dataclasses
import math
import threading
from pathlib import Path

import numpy as np

from nerfrpn_jax import files
from nerfrpn_jax.boxes import box_corners
from nerfrpn_jax.detect.visualize import BOX_EDGES, GT_COLOUR, PROPOSAL_CMAP
from nerfrpn_jax.view.content import BoxSet, ViewContent, load_content

GT_RGB = tuple(int(GT_COLOUR[i:i + 2], 16) for i in (1, 3, 5))  # the pictures' ground-truth colour
PROPOSAL_RGB = (255, 120, 0)  # proposals when not coloured by score
CAMERA_TRAIN_RGB = (90, 90, 90)
CAMERA_TEST_RGB = (40, 170, 60)
BOX_OPACITY = 0.12
EDGE_THICKNESS_PX = 3.0


@dataclasses.dataclass(frozen=True)
class ViewCamera:
    """A perspective camera in world metres: ``position`` looks at ``look_at`` with ``up``
    towards the top of the image; ``fov_y`` is the vertical field of view in radians."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    fov_y: float = math.radians(50.0)


def default_camera(frame) -> ViewCamera:
    """Looks down at the grid's centre from above its (-x, -y) side, 1.3 diagonals away."""
    lo, hi = np.asarray(frame.bbox_min, np.float64), np.asarray(frame.bbox_max, np.float64)
    centre = 0.5 * (lo + hi)
    direction = np.array([-0.45, -0.8, 1.5])
    position = centre + 1.3 * np.linalg.norm(hi - lo) * direction / np.linalg.norm(direction)
    return ViewCamera(tuple(float(v) for v in position), tuple(float(v) for v in centre))


def yaw_quaternion(theta) -> np.ndarray:
    """(..., ) yaw about +z (radians, counter-clockwise) -> (..., 4) unit quaternion (w, x, y, z)."""
    theta = np.asarray(theta, np.float64)
    zero = np.zeros_like(theta)
    return np.stack([np.cos(0.5 * theta), zero, zero, np.sin(0.5 * theta)], axis=-1)


def box_edges(boxes) -> np.ndarray:
    """(N, 7) boxes -> (12 N, 2, 3) float32 edge segments, same units."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    corners = np.asarray(box_corners(boxes), np.float64)  # (N, 8, 3)
    return corners[:, BOX_EDGES].reshape(-1, 2, 3).astype(np.float32)


def score_colours(scores) -> np.ndarray:
    """(N,) scores -> (N, 3) uint8 RGB: the best red, the worst yellow (linear in score)."""
    import matplotlib

    scores = np.asarray(scores, np.float64).reshape(-1)
    if len(scores) == 0:
        return np.zeros((0, 3), np.uint8)
    span = float(scores.max() - scores.min())
    t = (scores.max() - scores) / span if span > 0 else np.zeros_like(scores)
    rgba = matplotlib.colormaps[PROPOSAL_CMAP](t)
    return np.round(np.asarray(rgba)[:, :3] * 255).astype(np.uint8)


def _fmt(values) -> str:
    return ", ".join(f"{v:.3f}" for v in values)


def box_text(kind: str, index: int, boxes: BoxSet, best: tuple[float, int] | None, other: str) -> str:
    """Markdown of one box: kind and index, score, category, centre/size/yaw in metres and voxels."""
    w, v = boxes.boxes_world[index], boxes.boxes_voxel[index]
    lines = [f"**{kind} #{index}**"]
    if boxes.scores is not None:
        lines.append(f"score {boxes.scores[index]:.4g}")
    if boxes.categories is not None and boxes.categories[index]:
        lines.append(f"category {boxes.categories[index]}")
    lines += [
        f"centre (m): {_fmt(w[:3])}",
        f"size w, l, h (m): {_fmt(w[3:6])}",
        f"yaw: {math.degrees(w[6]):.1f} deg",
        f"voxels: {_fmt(v)}",
    ]
    if best is not None:
        lines.append(f"best 3D IoU with {other}: {best[0]:.3f} (#{best[1]})")
    return "  \n".join(lines)


def best_iou(boxes: BoxSet, index: int, other: BoxSet | None) -> tuple[float, int] | None:
    """The best 3D IoU of box ``index`` of ``boxes`` with a box of ``other``, and that box's index;
    None when ``other`` is missing or empty."""
    if other is None or not len(other):
        return None
    from nerfrpn_jax.boxes import rotated_iou_3d

    iou = np.asarray(rotated_iou_3d(boxes.boxes_voxel[index:index + 1].astype(np.float32),
                                    other.boxes_voxel.astype(np.float32)))[0]
    return float(iou.max()), int(iou.argmax())


class Viewer:
    """A running viewer: the viser server, what it shows and its GUI.

    Attributes:
      server: the `viser.ViserServer`.
      content: the `ViewContent` shown.
      camera: the initial `ViewCamera`.
      status_prefix: the first words of the GUI's status line (written once the whole scene
        has been sent; a browser that shows it has received the scene).
    """

    def __init__(self, server, content: ViewContent, camera: ViewCamera, *, alpha_threshold: float = 0.5,
                 top_k: int = 20, point_size: float | None = None):
        self.server = server
        self.content = content
        self.camera = camera
        self.status_prefix = f"Scene {content.name}:"
        self._lock = threading.Lock()
        server.scene.set_up_direction("+z")
        server.initial_camera.position = camera.position
        server.initial_camera.look_at = camera.look_at
        server.initial_camera.up = camera.up
        server.initial_camera.fov = camera.fov_y
        server.gui.configure_theme(show_share_button=False)
        server.gui.main_panel.dock_right()  # the panel beside the 3D view, not over it
        self._build(alpha_threshold, top_k, point_size)

    # ------------------------------------------------------------------ build

    def _build(self, alpha_threshold: float, top_k: int, point_size: float | None) -> None:
        c, gui, scene = self.content, self.server.gui, self.server.scene
        voxel = float(np.min(c.frame.voxel_size))
        with gui.add_folder("Grid"):
            self.alpha_slider = gui.add_slider("alpha >", min=0.0, max=0.99, step=0.01,
                                               initial_value=float(alpha_threshold))
            self.point_size = gui.add_slider("point size (m)", min=0.1 * voxel, max=3.0 * voxel,
                                             step=0.05 * voxel, initial_value=point_size or voxel)
        self.points = scene.add_point_cloud("/grid", np.zeros((1, 3), np.float32), np.zeros((1, 3), np.uint8),
                                            point_size=point_size or voxel, point_shape="square",
                                            precision="float32", point_shading="flat")
        self.alpha_slider.on_update(lambda _: self._refresh_points())
        self.point_size.on_update(lambda _: setattr(self.points, "point_size", float(self.point_size.value)))
        self._refresh_points()

        self.gt_handles, self.gt_labels, self.proposal_handles, self.proposal_labels = [], [], [], []
        self.show_labels = None
        has_labels = any(s is not None and s.categories is not None for s in (c.gt, c.proposals))
        if c.gt is not None:
            with gui.add_folder(f"Ground truth ({len(c.gt)})"):
                self.show_gt = gui.add_checkbox("show", True)
            self.gt_handles, self.gt_labels = self._add_boxes("gt", c.gt, GT_RGB, "ground truth",
                                                              c.proposals, "proposals")
            self.gt_edges = None
            self.show_gt.on_update(lambda _: self._refresh_gt())
            self._refresh_gt()
        if c.proposals is not None and len(c.proposals):
            scores = c.proposals.scores
            lo, hi = float(scores.min()), float(scores.max())
            with gui.add_folder(f"Proposals ({len(c.proposals)})"):
                self.show_proposals = gui.add_checkbox("show", True)
                self.top_k = gui.add_slider("top k", min=1, max=len(c.proposals), step=1,
                                            initial_value=min(top_k, len(c.proposals)))
                self.min_score = gui.add_slider("score >=", min=lo, max=max(hi, lo + 1e-6),
                                                step=max(hi - lo, 1e-6) / 100, initial_value=lo)
                self.by_score = gui.add_checkbox("colour by score", True)
            self.proposal_handles, self.proposal_labels = self._add_boxes(
                "proposal", c.proposals, PROPOSAL_RGB, "proposal", c.gt, "ground truth")
            self.proposal_edges = None
            for h in (self.show_proposals, self.top_k, self.min_score, self.by_score):
                h.on_update(lambda _: self._refresh_proposals())
            self._refresh_proposals()
        if has_labels:
            self.show_labels = gui.add_checkbox("category labels", True)
            self.show_labels.on_update(lambda _: (self._refresh_gt(), self._refresh_proposals()))
        if c.cameras is not None and len(c.cameras):
            with gui.add_folder(f"Cameras ({len(c.cameras)})"):
                self.show_cameras = gui.add_checkbox("show", True)
            self.camera_handles = self._add_cameras()
            self.show_cameras.on_update(
                lambda _: [setattr(h, "visible", self.show_cameras.value) for h in self.camera_handles])
        with gui.add_folder("Selected box"):
            self.selected = gui.add_markdown("click a box")
        self.status = gui.add_markdown(self._status())

    def _add_boxes(self, kind: str, boxes: BoxSet, rgb, title: str, other: BoxSet | None, other_name: str):
        handles, labels = [], []
        world = boxes.boxes_world
        quats = yaw_quaternion(world[:, 6])
        for i in range(len(boxes)):
            h = self.server.scene.add_box(
                f"/{kind}/{i:03d}", color=rgb, dimensions=tuple(float(v) for v in world[i, 3:6]),
                opacity=BOX_OPACITY, position=tuple(float(v) for v in world[i, :3]), wxyz=tuple(quats[i]),
                cast_shadow=False, receive_shadow=False, side="double")
            h.on_click(lambda _, i=i: self._select(title, i, boxes, other, other_name))
            handles.append(h)
            if boxes.categories is not None:
                top = world[i, :3] + np.array([0.0, 0.0, 0.5 * world[i, 5]])
                labels.append(self.server.scene.add_label(
                    f"/{kind}_labels/{i:03d}", boxes.categories[i] or "", position=tuple(float(v) for v in top),
                    anchor="bottom-center"))
        return handles, labels

    def _select(self, title: str, index: int, boxes: BoxSet, other: BoxSet | None, other_name: str) -> None:
        """Shows the numbers of a clicked box (its IoU is computed on the first click)."""
        self.selected.content = box_text(title, index, boxes, best_iou(boxes, index, other), other_name)

    def _add_cameras(self) -> list:
        from viser import transforms

        cams, handles = self.content.cameras, []
        scale = 0.04 * float(np.linalg.norm(np.asarray(self.content.frame.bbox_max)
                                            - np.asarray(self.content.frame.bbox_min)))
        for i in range(len(cams)):
            wxyz = transforms.SO3.from_matrix(cams.c2w[i, :3, :3]).wxyz
            handles.append(self.server.scene.add_camera_frustum(
                f"/cameras/{i:03d}", fov=float(cams.fov_y[i]), aspect=float(cams.aspect), scale=scale,
                color=CAMERA_TEST_RGB if cams.held_out[i] else CAMERA_TRAIN_RGB, wxyz=tuple(wxyz),
                position=tuple(float(v) for v in cams.c2w[i, :3, 3]), thickness=1.5, thickness_units="screen",
                cast_shadow=False, receive_shadow=False))
        return handles

    # ---------------------------------------------------------------- refresh

    def _refresh_points(self) -> None:
        c = self.content
        keep = c.alpha > float(self.alpha_slider.value)
        self.points_shown = int(keep.sum())
        with self.server.atomic():
            if self.points_shown:
                self.points.points = c.points_world[keep]
                self.points.colors = c.colours[keep]
            self.points.visible = bool(self.points_shown)
        if hasattr(self, "status"):
            self.status.content = self._status()

    def _set_edges(self, attr: str, name: str, boxes, colours) -> None:
        handle = getattr(self, attr)
        if handle is not None:
            handle.remove()
            setattr(self, attr, None)
        if len(boxes):
            segments = box_edges(boxes)
            seg_colours = np.repeat(np.asarray(colours, np.uint8).reshape(-1, 1, 3), len(BOX_EDGES), axis=0)
            setattr(self, attr, self.server.scene.add_line_segments(
                name, segments, np.repeat(seg_colours, 2, axis=1), thickness=EDGE_THICKNESS_PX,
                thickness_units="screen"))

    def _labels_on(self) -> bool:
        return self.show_labels is None or bool(self.show_labels.value)

    def _refresh_gt(self) -> None:
        gt = self.content.gt
        if gt is None:
            return
        on = bool(self.show_gt.value)
        with self._lock, self.server.atomic():
            for h in self.gt_handles:
                h.visible = on
            for h in self.gt_labels:
                h.visible = on and self._labels_on()
            shown = gt.boxes_world if on else gt.boxes_world[:0]
            self._set_edges("gt_edges", "/gt_edges", shown, np.tile(GT_RGB, (len(shown), 1)))

    def shown_proposals(self) -> np.ndarray:
        """(N,) bool: the proposals the GUI's show / top k / score sliders keep."""
        p = self.content.proposals
        if p is None or not len(p) or not self.show_proposals.value:
            return np.zeros(0 if p is None else len(p), bool)
        return (np.arange(len(p)) < int(self.top_k.value)) & (p.scores >= float(self.min_score.value) - 1e-12)

    def _refresh_proposals(self) -> None:
        p = self.content.proposals
        if p is None or not len(p):
            return
        keep = self.shown_proposals()
        colours = score_colours(p.scores) if self.by_score.value else np.tile(PROPOSAL_RGB, (len(p), 1))
        with self._lock, self.server.atomic():
            for i, h in enumerate(self.proposal_handles):
                h.visible = bool(keep[i])
                h.color = tuple(int(v) for v in colours[i])
            for i, h in enumerate(self.proposal_labels):
                h.visible = bool(keep[i]) and self._labels_on()
            self._set_edges("proposal_edges", "/proposal_edges", p.boxes_world[keep], colours[keep])
        if hasattr(self, "status"):
            self.status.content = self._status()

    def _status(self) -> str:
        c = self.content
        parts = [f"{self.status_prefix} {self.points_shown} of {len(c.alpha)} voxels shown"]
        if c.gt is not None:
            parts.append(f"{len(c.gt)} ground-truth boxes")
        if c.proposals is not None:
            shown = int(self.shown_proposals().sum()) if len(c.proposals) else 0
            parts.append(f"{shown} of {len(c.proposals)} proposals")
        if c.cameras is not None:
            parts.append(f"{len(c.cameras)} cameras")
        return ", ".join(parts) + "; units: metres, z up"

    # ---------------------------------------------------------------- serve

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{self.port}/"

    def export_html(self, path) -> Path:
        """Writes viser's standalone HTML page of the current scene (no GUI) to ``path``."""
        return files.write_text(path, self.server.get_scene_serializer().as_html())

    def notebook(self, height: int = 520, static: bool = False):
        """Shows the viewer in a notebook cell: live (Colab: through the kernel's port proxy), or
        with ``static`` the current scene embedded in the cell (no server needed, no sliders)."""
        if static:
            self.server.get_scene_serializer().show(height=height)
            return
        try:
            from google.colab import output  # type: ignore[import-not-found]
        except ImportError:
            from IPython.display import IFrame, display

            display(IFrame(self.url, width="100%", height=height))
        else:
            output.serve_kernel_port_as_iframe(self.port, height=height)

    def stop(self) -> None:
        self.server.stop()


def show(features, *, density: str | None = None, gt: bool = False, proposals=None, checkpoint=None,
         nerf_run=None, host: str = "127.0.0.1", port: int = 8080, alpha_threshold: float = 0.5,
         top_k: int = 20, max_points: int = 300_000, max_proposals: int = 200,
         camera: ViewCamera | None = None, verbose: bool = True) -> Viewer:
    """Serves the viewer of one grid (module doc) and returns the running `Viewer`.

    Args:
      features, density, gt, proposals, checkpoint, nerf_run, max_points, max_proposals: what
        to show, as in `nerfrpn_jax.view.content.load_content`.
      host, port: where to serve (port 0: a free one; a busy port moves to the next free one).
      alpha_threshold: the alpha slider's initial value.
      top_k: the proposals shown at first.
      camera: the initial camera (default: `default_camera` of the grid).
      verbose: let viser print its address table.
    """
    import viser

    min_alpha = min(0.05, float(alpha_threshold))
    content = load_content(features, density=density, gt=gt, proposals=proposals, checkpoint=checkpoint,
                           nerf_run=nerf_run, min_alpha=min_alpha, max_points=max_points,
                           max_proposals=max_proposals)
    server = viser.ViserServer(host=host, port=port, label=f"nerfrpn view: {content.name}", verbose=verbose)
    try:
        return Viewer(server, content, camera or default_camera(content.frame),
                      alpha_threshold=alpha_threshold, top_k=top_k)
    except BaseException:
        server.stop()
        raise
