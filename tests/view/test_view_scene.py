"""The viser scene and GUI of `nerfrpn view` without a browser: what the sliders keep, the
static HTML export, the command's outputs and its one-line errors."""

import numpy as np
import pytest
import view_helpers as vh

from nerfrpn_jax.cli import main
from nerfrpn_jax.view import scene


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    return vh.make_scene(tmp_path_factory.mktemp("view_scene"))


@pytest.fixture(scope="module")
def viewer(paths):
    v = scene.show(paths["features"], gt=True, proposals=paths["proposals"], nerf_run=paths["run"], port=0,
                   verbose=False)
    yield v
    v.stop()


def test_sliders_choose_points_and_proposals(viewer):
    c = viewer.content
    assert viewer.points_shown == int((c.alpha > 0.5).sum()) > 0
    assert len(viewer.points.points) == viewer.points_shown
    viewer.alpha_slider.value = 0.2  # the faint (alpha 0.3) voxels appear
    assert viewer.points_shown == int((c.alpha > 0.2).sum()) == int((c.alpha > 0.5).sum()) + 8
    viewer.alpha_slider.value = 0.5

    assert viewer.shown_proposals().tolist() == [True, True]
    viewer.min_score.value = 0.5
    assert viewer.shown_proposals().tolist() == [True, False]
    assert [h.visible for h in viewer.proposal_handles] == [True, False]
    assert len(viewer.proposal_edges.points) == 12
    viewer.min_score.value = float(c.proposals.scores.min())
    viewer.top_k.value = 1
    assert viewer.shown_proposals().tolist() == [True, False]
    viewer.top_k.value = 2
    viewer.by_score.value = False
    assert viewer.proposal_handles[1].color == scene.PROPOSAL_RGB
    viewer.by_score.value = True
    assert viewer.proposal_handles[1].color == (255, 255, 0)
    assert "2 of 2 proposals" in viewer.status.content and "2 cameras" in viewer.status.content

    viewer.show_gt.value = False
    assert not any(h.visible for h in viewer.gt_handles + viewer.gt_labels) and viewer.gt_edges is None
    viewer.show_gt.value = True
    assert all(h.visible for h in viewer.gt_handles) and len(viewer.gt_edges.points) == 24
    assert [h.text for h in viewer.gt_labels] == vh.CATEGORIES
    assert len(viewer.camera_handles) == 2


def test_click_shows_the_numbers(viewer):
    viewer._select("ground truth", 1, viewer.content.gt, viewer.content.proposals, "proposals")
    assert "**ground truth #1**" in viewer.selected.content and "category cabinet" in viewer.selected.content
    assert "best 3D IoU with proposals" in viewer.selected.content


def test_export_html_is_a_standalone_page(viewer, tmp_path):
    path = viewer.export_html(tmp_path / "scene.html")
    text = path.read_text()
    assert text.startswith("<!doctype html>") and "window.__VISER_EMBED_DATA__=" in text
    assert len(text) > 100_000


def test_cli_export(paths, tmp_path, capsys):
    out = tmp_path / "scene.html"
    code = main(["view", "--features", str(paths["features"]), "--gt", "--proposals", str(paths["proposals"]),
                 "--export", str(out)])
    printed = capsys.readouterr().out
    assert code == 0 and out.is_file() and f"wrote {out}" in printed
    assert "Scene room: 567 of 575 voxels shown, 2 ground-truth boxes, 2 of 2 proposals" in printed


@pytest.mark.parametrize("extra, message", [
    (["--alpha-threshold", "1.5"], "--alpha-threshold must lie in [0, 1)"),
    (["--top-k", "0"], "--top-k must be >= 1"),
    (["--nerf-run", "/nonexistent/run"], "NeRF run folder not found"),
    (["--proposals", "/nonexistent/proposals.json"], "proposals file not found"),
])
def test_cli_errors_are_one_line_exit_2(paths, capsys, extra, message):
    code = main(["view", "--features", str(paths["features"]), "--export", "/nonexistent/x.html", *extra])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert err.startswith("nerfrpn view: error: ")


def test_cli_gt_outside_dataset(paths, tmp_path, capsys):
    lonely = tmp_path / "lonely.npz"
    lonely.write_bytes(paths["features"].read_bytes())
    assert main(["view", "--features", str(lonely), "--gt", "--export", str(tmp_path / "x.html")]) == 2
    assert "--gt: no ground truth" in capsys.readouterr().err
    assert not (tmp_path / "x.html").exists()
    assert np.load(lonely)["rgbsigma"].shape == vh.SHAPE + (4,)
