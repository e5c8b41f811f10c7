"""`nerfrpn view` in a real browser: headless Chromium loads the page, and the screenshot must
show the scene, with the box colours where the boxes project, and a console without errors.

Without a browser the test is skipped (with the reason) outside CI and fails in CI
(``NERFRPN_CI=1``, set by .ci/run, which installs Chromium). ``NERFRPN_VIEW_SCREENSHOT=PATH``
also keeps the screenshot there.
"""

import os

import numpy as np
import pytest
import view_helpers as vh

from nerfrpn_jax.boxes import box_corners
from nerfrpn_jax.view import browser, scene

WIDTH, HEIGHT = 800, 520
GIZMO_PX = 80  # viser's axes gizmo, bottom left of the canvas


def _require_browser():
    if browser.find_browser() is None:
        reason = f"no Chromium on this machine (tried $NERFRPN_BROWSER, {', '.join(browser.BROWSER_NAMES)})"
        if os.environ.get("NERFRPN_CI"):
            pytest.fail(f"{reason}: .ci/run must install it (apt-get install -y chromium)")
        pytest.skip(f"{reason}; install the Debian package chromium to run this test")


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    _require_browser()
    paths = vh.make_scene(tmp_path_factory.mktemp("view_browser"))
    viewer = scene.show(paths["features"], gt=True, proposals=paths["proposals"], nerf_run=paths["run"],
                        port=0, verbose=False)
    try:
        capture = browser.capture(viewer.url, width=WIDTH, height=HEIGHT, wait_text=viewer.status_prefix,
                                  timeout_s=240)
    finally:
        viewer.stop()
    keep = os.environ.get("NERFRPN_VIEW_SCREENSHOT")
    if keep:
        with open(keep, "wb") as f:
            f.write(capture.png)
    return viewer, capture


def _cyan(img):  # the ground-truth colour (0, 229, 255), lit and blended
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (g - r > 50) & (b - r > 50) & (np.abs(g - b) < 60)


def _red(img):  # the best proposal (255, 0, 0)
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 180) & (g < 90) & (b < 90)


def _yellow(img):  # the worst proposal (255, 255, 0)
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return (r > 180) & (g > 180) & (b < 110)


def _box_masks(boxes_world, camera, rect, shape, dilate=3):
    masks = []
    for box in boxes_world:
        pixels = vh.project(np.asarray(box_corners(box[None]))[0], camera, rect)
        masks.append(vh.hull_mask(pixels, shape, dilate))
    return masks


def test_page_shows_the_scene_not_a_blank_canvas(shot):
    _, capture = shot
    assert capture.image.shape == (HEIGHT, WIDTH, 3)
    x, y, w, h = capture.canvas_rect
    assert w > 0.4 * WIDTH and h > 0.9 * HEIGHT, capture.canvas_rect
    canvas = capture.image[int(y):int(y + h), int(x):int(x + w)]
    grey = (np.abs(canvas.astype(int) - 128).max(axis=-1) < 20).mean()  # the floor's 0.5 grey voxels
    assert grey > 0.05, f"only {grey:.1%} of the canvas shows the grid's grey voxels"
    assert len(np.unique(canvas.reshape(-1, 3), axis=0)) > 50
    assert capture.canvas_visible.mean() > 0.3


def _scene_pixels(capture):
    """Where the canvas shows the scene: not covered, and not the axes gizmo (red, green and blue
    axes with a yellow centre) in its bottom-left corner."""
    visible = capture.canvas_visible.copy()
    x, y, _, h = (int(v) for v in capture.canvas_rect)
    visible[y + h - GIZMO_PX:y + h, x:x + GIZMO_PX] = False
    return visible


def test_box_colours_are_where_the_boxes_project(shot):
    viewer, capture = shot
    img, visible = capture.image, _scene_pixels(capture)
    camera, rect = viewer.camera, capture.canvas_rect
    gt_masks = _box_masks(viewer.content.gt.boxes_world, camera, rect, img.shape[:2])
    prop_masks = _box_masks(viewer.content.proposals.boxes_world, camera, rect, img.shape[:2])
    for m in gt_masks + prop_masks:  # the test scene must project into the visible canvas
        assert (m & visible).sum() > 0.8 * m.sum() > 200

    cyan, red, yellow = _cyan(img) & visible, _red(img) & visible, _yellow(img) & visible
    for i, m in enumerate(gt_masks):
        assert (cyan & m).sum() >= 30, f"ground-truth box {i}: {(cyan & m).sum()} cyan pixels there"
    assert (red & prop_masks[0]).sum() >= 30, "no red (best proposal) pixels in its projection"
    assert (yellow & prop_masks[1]).sum() >= 30, "no yellow (worst proposal) pixels in its projection"
    gt_union, prop_union = np.any(gt_masks, axis=0), np.any(prop_masks, axis=0)
    assert (cyan & ~gt_union).sum() <= 0.05 * cyan.sum(), "cyan pixels away from the ground-truth boxes"
    assert ((red | yellow) & ~prop_union).sum() <= 0.05 * (red | yellow).sum(), "proposal colours elsewhere"
    # The faint blue voxels (alpha 0.3) are below the initial alpha threshold 0.5.
    r, g, b = (img[..., i].astype(int) for i in range(3))
    assert ((b - r > 80) & (b - g > 80) & visible).sum() < 20


def test_browser_console_has_no_errors(shot):
    _, capture = shot
    assert capture.console, "no console messages were collected at all"
    assert not capture.errors(), [m.text for m in capture.errors()]


def test_find_browser_honours_the_override(monkeypatch, tmp_path):
    exe = tmp_path / "my-chromium"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    monkeypatch.setenv("NERFRPN_BROWSER", str(exe))
    assert browser.find_browser() == str(exe)
    monkeypatch.setenv("NERFRPN_BROWSER", str(tmp_path / "missing"))
    assert browser.find_browser() is None
    with pytest.raises(browser.BrowserError, match="no Chromium"):
        browser.capture("http://127.0.0.1:1/", browser=None)
