"""Scene editing in a generated room: remove one labelled object with `nerfrpn edit`, then
check the renders against the generator's mesh and detect again on the edited field.

The field is `oracle_field` of the room's oracle grid (see there why not a fitted NeRF);
the capture is the generator's posed RGB-D renders (32 x 32, 3 general views and one
close-up per object). Depth is compared along each pixel's ray (metres): the edited field's
rendered depth where the full mesh shows the removed object must reach what the generator's
mesh WITHOUT the object shows there.
"""

import dataclasses
import json

import numpy as np
import pytest

from nerfrpn_jax.cli import main
from nerfrpn_jax.data.synth.mesh import RoomMesh
from nerfrpn_jax.data.synth.scene import generate_scene
from nerfrpn_jax.data.synth.transforms import ViewConfig, write_nerf_scene
from nerfrpn_jax.nerf import edit as nerf_edit
from nerfrpn_jax.nerf import ngp_snapshot, rays, run_folder
from nerfrpn_jax.nerf.fit_config import DEFAULT_OCCUPANCY, TrainConfig
from nerfrpn_jax.pipeline import edit
from oracle_field import oracle_field

SEED = 9_100_002  # an unseen room for the shipped model (its training seeds are scene_seed(0, i < 360))
MARGIN = 0.02  # metres
DEPTH_TOLERANCE = 0.1  # metres: about one voxel of the 64-voxel oracle grid (0.09 m here)
TOP_K = 20


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """The room, its capture, a run folder of its oracle field, a proposals.json of its
    labelled boxes, and the run folder `nerfrpn edit` made by removing the largest object."""
    from nerfrpn_jax.detect.proposals import Proposals, save_proposals

    tmp = tmp_path_factory.mktemp("edit_room")
    scene = generate_scene(SEED, 64, name="room")
    capture = tmp / "capture"
    meta = write_nerf_scene(scene, capture, ViewConfig(general=3, per_object=1, size=32, test_every=0))
    cameras = rays.read_scene(str(capture), holdout_every=0).all_cameras
    params, field_config = oracle_field(scene.rgbsigma, scene.frame)
    lo, hi = scene.frame.bbox_min, scene.frame.bbox_max
    train_config = TrainConfig(background=(0.0, 0.0, 0.0))
    config = edit.fresh_run_config(field_config, lo, hi, source="oracle grid", train_config=train_config)
    grid = edit.field_occupancy(params, field_config, DEFAULT_OCCUPANCY, lo, hi)
    run = edit.write_run(tmp / "run", config, edit.cameras_record(cameras, str(capture)), params, grid, 0,
                         train_config)
    save_proposals(tmp / "labels", Proposals(scene.boxes_voxel, np.ones(len(scene.boxes_voxel)), scene.frame,
                                             "labels", "generator label"))
    target = int(np.argmax(np.prod(scene.boxes_world[:, 3:6], axis=1)))
    out = tmp / "edited"
    code = main(["edit", "--nerf-run", str(run), "--proposals", str(tmp / "labels" / "proposals.json"),
                 "--remove", str(target), "--out", str(out), "--margin", str(MARGIN), "--views", "2"])
    assert code == 0
    closeup = [i for i, f in enumerate(meta["frames"]) if f["object_index"] == target]
    return dict(scene=scene, run=run, out=out, target=target, tmp=tmp, views=closeup + [0, 1, 2])


def test_edit_writes_a_run_folder_a_snapshot_and_a_picture(room):
    scene, out, target = room["scene"], room["out"], room["target"]
    edited = run_folder.load_run(str(out))
    expected = nerf_edit.enlarge(scene.boxes_world[[target]], MARGIN)
    np.testing.assert_allclose(np.asarray(edited.field_config.removed_boxes), expected, atol=1e-5)
    record = json.loads((out / edit.EDIT_FILE).read_text())
    assert record["removed_ids"] == [target] and record["margin_m"] == MARGIN
    frame_png = str(room["tmp"] / "frame.png")
    assert main(["nerf", "render", "--run", str(out), "--out", frame_png, "--frame", "0"]) == 0

    snap = ngp_snapshot.import_snapshot(str(out / edit.SNAPSHOT_FILE))
    size = snap.density_grid.shape[1]
    q = (np.stack(np.meshgrid(*[np.arange(size)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) / size
    centres = snap.field_config.frame.field_to_world(q)  # cascade 0 spans the unit cube
    inside = np.asarray(nerf_edit.inside_boxes(centres, expected))
    thickness = snap.density_grid[0].reshape(-1)
    assert inside.sum() > 100 and thickness[inside].max() == 0.0
    assert (thickness[~inside] > 0.01).sum() > 1000

    from PIL import Image

    picture = np.asarray(Image.open(out / edit.PICTURE_FILE))
    assert picture.shape == (2 * 32 + 2, 4 * 32 + 3 * 2, 3)


def _mesh_without(scene, owner):
    keep = scene.parts.owner != owner
    parts = dataclasses.replace(scene.parts, **{f.name: getattr(scene.parts, f.name)[keep]
                                                for f in dataclasses.fields(scene.parts)})
    return RoomMesh(parts)


def test_removed_object_reveals_what_lies_behind_it_and_nothing_else_changes(room):
    scene, target = room["scene"], room["target"]
    before_run, after_run = run_folder.load_run(str(room["run"])), run_folder.load_run(str(room["out"]))
    cameras = before_run.test_cameras if len(before_run.test_cameras) else before_run.train_cameras

    def render(r):
        return edit.render_views(r.params, r.field_config, r.grid, cameras, room["views"], r.render_config,
                                 (0.0, 0.0, 0.0))

    before, after = render(before_run), render(after_run)
    without = _mesh_without(scene, target)
    voxel = float(scene.frame.voxel_size.max())
    clear_of = nerf_edit.enlarge(np.asarray(after_run.field_config.removed_boxes), voxel)
    n_target = n_other = n_exact = 0
    for view, (rgb0, d0), (rgb1, d1) in zip(room["views"], before, after):
        o, d = (a.reshape(-1, 3).astype(np.float64) for a in rays.camera_rays(cameras, view))
        t_full, face = scene.mesh.cast(o, d)
        t_behind, _ = without.cast(o, d)
        owner = np.where(face >= 0, scene.parts.owner[scene.mesh.face_part[np.maximum(face, 0)]], -9)
        d0, d1 = d0.reshape(-1), d1.reshape(-1)
        hit = owner == target
        n_target += hit.sum()
        if hit.any():  # the field is faithful before the edit, and reaches what lies behind after
            assert np.median(np.abs(d0[hit] - t_full[hit])) < DEPTH_TOLERANCE
            assert np.mean(np.abs(d1[hit] - t_behind[hit]) < DEPTH_TOLERANCE) >= 0.9
            assert np.median(np.abs(d1[hit] - t_behind[hit])) < DEPTH_TOLERANCE
        # Pixels of the other objects whose rays stay clear of the removed box (grown by one
        # voxel, the field's blur) up to where the field's ray ends (a thin lamp pole can be
        # half transparent in the 64-voxel field: the ray then ends behind it) are unchanged:
        # most exactly, a few within 1 cm and 0.03 in RGB (rays through occupancy cells the
        # edit recomputed place their samples differently).
        steps = np.linspace(0.0, 1.0, 256)[None, :, None]
        reach = np.minimum(np.maximum(t_full, d0), 50.0) + voxel
        path = o[:, None] + reach[:, None, None] * steps * d[:, None]
        crosses = np.asarray(nerf_edit.inside_boxes(path, clear_of)).any(axis=1)
        other = (owner >= 0) & (owner != target) & ~crosses
        np.testing.assert_allclose(d1[other], d0[other], atol=1e-2)
        np.testing.assert_allclose(rgb1.reshape(-1, 3)[other], rgb0.reshape(-1, 3)[other], atol=0.03)
        exact = np.abs(d1[other] - d0[other]) < 1e-5
        n_other += other.sum()
        n_exact += exact.sum()
    assert n_target > 100 and n_other > 100 and n_exact >= 0.95 * n_other


@pytest.mark.slow  # two compiles of the shipped model's 64^3 graph (the edit changes the static field)
def test_detecting_on_the_edited_field_no_longer_proposes_the_object(room):
    import jax

    from nerfrpn_jax.boxes import rotated_iou_3d
    from nerfrpn_jax.train.trained_model import load_model
    from nerfrpn_jax.nerf import sampler
    from nerfrpn_jax.pipeline import graph

    scene, target = room["scene"], room["target"]
    model = load_model()
    best = []
    for run_dir in (room["run"], room["out"]):
        run = run_folder.load_run(str(run_dir))
        plan = graph.make_plan(run.field_config, scene.frame, sampler.sphere_directions(4),
                               trained_max_res=model.trained_max_res,
                               pad_multiple=max(model.detector.strides))
        props = jax.device_get(graph.compile_proposals(model.detector, plan, top_k=TOP_K)(run.params,
                                                                                           model.variables))
        boxes = props["boxes"][props["valid"]]
        iou = np.asarray(rotated_iou_3d(boxes, scene.boxes_voxel))
        best.append(iou.max(axis=0))
    before, after = best
    assert before[target] > 0.5, before
    assert after[target] < 0.25, after
    others = np.arange(len(before)) != target
    assert np.mean(after[others] > 0.25) >= np.mean(before[others] > 0.25) - 0.15, (before, after)


def test_edit_rejects_bad_input_with_one_line(room, capsys):
    labels = str(room["tmp"] / "labels" / "proposals.json")
    args = ["edit", "--nerf-run", str(room["run"]), "--proposals", labels, "--out", str(room["tmp"] / "bad")]
    assert main(args + ["--remove", "99"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("nerfrpn edit: error: --remove 99") and "\n" not in err
    assert main(args + ["--score-above", "1.5"]) == 2
    assert "no proposal selected" in capsys.readouterr().err
    missing = ["edit", "--nerf-run", str(room["tmp"] / "nope"), "--proposals", labels, "--remove", "0",
               "--out", str(room["tmp"] / "bad")]
    assert main(missing) == 2
    assert not (room["tmp"] / "bad").exists()


@pytest.mark.slow  # renders two 128 x 128 ring views
def test_edit_an_instant_ngp_snapshot(tmp_path):
    """--ngp: the snapshot becomes a run folder (ring cameras around its cube), edited."""
    from tests.pipeline.conftest import tiny_field
    from nerfrpn_jax.boxes import GridFrame
    from nerfrpn_jax.detect.proposals import Proposals, save_proposals

    params, config = tiny_field()
    snapshot = tmp_path / "tiny.ingp"
    ngp_snapshot.export_snapshot(str(snapshot), params, config, density_grid=False)
    frame = GridFrame((0.0, 0.0, 0.0), (2.0, 1.5, 1.0), (20, 15, 10))
    save_proposals(tmp_path / "det", Proposals(np.array([[10.0, 7.5, 5.0, 6.0, 4.0, 4.0, 0.3]]), [0.9], frame,
                                               "labels", "hand-made"))
    out = tmp_path / "edited"
    assert main(["edit", "--ngp", str(snapshot), "--proposals", str(tmp_path / "det" / "proposals.json"),
                 "--score-above", "0.5", "--out", str(out), "--views", "1", "--no-snapshot"]) == 0
    run = run_folder.load_run(str(out))
    np.testing.assert_allclose(run.field_config.removed_boxes[0],
                               [1.0, 0.75, 0.5, 0.6 + 2 * edit.DEFAULT_MARGIN, 0.4 + 2 * edit.DEFAULT_MARGIN,
                                0.4 + 2 * edit.DEFAULT_MARGIN, 0.3], atol=1e-5)
    assert len(run.train_cameras) == 4 and (out / edit.PICTURE_FILE).is_file()
    assert not (out / edit.SNAPSHOT_FILE).exists()
