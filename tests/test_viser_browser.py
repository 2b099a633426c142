"""workbench.viser_app in a real browser: headless Debian Chromium driven by Playwright (nothing downloaded).

Skipped, visibly, when ``/usr/bin/chromium`` (apt ``chromium``) or the ``playwright`` Python package is missing.
Rendering is Chromium's software WebGL (SwiftShader), so the cloud is kept at 20k points (VISUALIZATION.md §6).
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest
import torch
from conftest import tiny_config

from workbench.viser_app import CHROMIUM, CHROMIUM_ARGS, LAYERS, ViewFrame, WorkbenchApp, start_server

VIEW = {"width": 1024, "height": 700}
SCENE_WIDTH = 660  # left part of the page: the 3D canvas without the GUI panel floating on the right


def _wait(cond: Callable[[], bool], timeout: float, what: str, step: float = 0.1) -> None:
    deadline = time.time() + timeout
    while not cond():
        if time.time() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(step)


@pytest.fixture(scope="module")
def browser_app() -> Iterator[tuple[WorkbenchApp, object]]:
    """The app on the simulated KITTI frame (tiny model) and a connected headless Chromium page."""
    if not CHROMIUM.is_file():
        pytest.skip(f"{CHROMIUM} not found: install Debian's chromium (scripts/setup.sh does)")
    sync_api = pytest.importorskip("playwright.sync_api", reason="the playwright Python package is not installed")
    from detector.data.sim import dataset_preset, simulate_frame
    from detector.model import PopRcnn

    frame = simulate_frame(dataset_preset("kitti"), seed=0, index=0)
    torch.manual_seed(0)
    model = PopRcnn(tiny_config(score_thresh=0.0)).eval()
    out = model.detect(frame.points, trace=True)
    assert len(out.detections) >= 2
    app = WorkbenchApp(
        start_server(), [ViewFrame(frame.frame_id, out.trace)].__getitem__, 1, model.cfg.class_names, max_points=20000
    )
    pw = sync_api.sync_playwright().start()
    browser = None
    try:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=list(CHROMIUM_ARGS), headless=True)
        page = browser.new_page(viewport=VIEW)
        page.goto(app.url)
        page.wait_for_selector("canvas", timeout=30000)
        _wait(lambda: len(app.server.get_clients()) == 1, 30, "the page to connect")
        yield app, page
    finally:
        if browser is not None:
            browser.close()
        pw.stop()
        app.stop()


def _client(app: WorkbenchApp):
    return next(iter(app.server.get_clients().values()))


def _shot(page) -> np.ndarray:
    from PIL import Image

    png = page.screenshot(clip={"x": 0, "y": 0, "width": SCENE_WIDTH, "height": VIEW["height"]})
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)


def _settled_shot(page, timeout: float = 30.0, min_std: float = 0.0) -> np.ndarray:
    """A screenshot once two consecutive ones agree (the renderer has caught up), optionally not blank."""
    deadline = time.time() + timeout
    prev = _shot(page)
    while True:
        time.sleep(0.7)
        cur = _shot(page)
        if np.abs(cur - prev).mean() < 0.05 and cur.std() > min_std:
            return cur
        if time.time() > deadline:
            raise AssertionError("the canvas did not settle")
        prev = cur


def _look(app: WorkbenchApp, look_at: np.ndarray, offset: tuple[float, float, float]) -> None:
    cam = _client(app).camera
    target = np.asarray(look_at, np.float64)
    cam.position = target + np.asarray(offset, np.float64)
    cam.look_at = target  # after the position: setting the position alone moves the look-at point along with it
    _wait(lambda: np.allclose(cam.look_at, target, atol=0.05), 10, "the browser to take the camera pose")


def test_default_view_frames_the_boxes(browser_app) -> None:
    """Before anything moves the camera: the page opens on the chase view, with box pixels in the middle of the view
    (the boxes are the only saturated colours: points, background and GUI are low-chroma)."""
    app, page = browser_app
    cam = _client(app).camera
    _wait(lambda: np.allclose(cam.look_at, app.initial_pose[1], atol=0.05), 10, "the page to open on the chase view")
    np.testing.assert_allclose(cam.position, app.initial_pose[0], atol=0.05)
    shot = _settled_shot(page, min_std=5.0)
    h, w = shot.shape[:2]
    centre = shot[h // 5 : 4 * h // 5, w // 8 : 7 * w // 8]
    chroma = centre.max(axis=2) - centre.min(axis=2)
    boxes = int((chroma > 80).sum())
    assert boxes > 100, f"only {boxes} saturated (box) pixels in the central region of the default view"
    assert boxes / chroma.size < 0.2  # and not a view filled by one box from inside it


def test_page_shows_cloud_and_layer_toggle_changes_it(browser_app) -> None:
    app, page = browser_app
    _look(app, np.array([20.0, 0.0, -1.5]), (-25.0, 0.0, 25.0))
    before = _settled_shot(page, min_std=10.0)
    scene = before[220:620]  # below the "software WebGL" notice, above the axes gizmo
    background = np.median(scene.reshape(-1, 3), axis=0)
    drawn = np.abs(scene - background).max(axis=2) > 30
    assert drawn.mean() > 0.01, f"canvas looks blank: {drawn.mean():.2%} of the pixels differ from the background"
    assert len(np.unique(scene.reshape(-1, 3), axis=0)) > 300  # many point colours (intensity colour map)
    assert app.layer_boxes["points"].value
    page.get_by_role("checkbox").nth(list(LAYERS).index("points")).click()  # the "points" checkbox, in the page
    points = app.layer_handles("points")[0]
    _wait(lambda: not points.visible, 10, "the checkbox change to hide the points layer on the server")
    assert not app.layer_boxes["points"].value
    after = _settled_shot(page)
    changed = np.abs(after - before).max(axis=2) > 30
    assert changed.mean() > 0.005, f"only {changed.mean():.2%} of the pixels changed after hiding the points"
    page.get_by_role("checkbox").nth(list(LAYERS).index("points")).click()
    _wait(lambda: points.visible, 10, "the checkbox to switch the points back on")


def test_score_slider_in_page_hides_boxes(browser_app) -> None:
    app, page = browser_app
    n = len(app.layer_handles("detections"))
    assert len(app.visible_detections()) == n
    slider = page.get_by_role("slider").first  # the only enabled slider: "score ≥" (one frame: frame slider off)
    slider.focus()
    page.keyboard.press("End")  # score threshold 1.0: every box hidden
    _wait(lambda: f"0 of {n} detections shown" in app.count_info.content, 10, "the slider to hide every box")
    assert float(app.score_slider.value) == 1.0
    assert app.visible_detections() == []
    page.keyboard.press("Home")
    _wait(lambda: len(app.visible_detections()) == n, 10, "the boxes to come back")


def test_click_on_box_selects_roi(browser_app) -> None:
    """A real mouse click on the canvas, over the box: the browser sends the click's ray (viser's
    ``ScenePointerMessage``), and the app's scene-level ``on_click`` callback picks the box and selects its RoI."""
    app, page = browser_app
    app.select_detection(None)
    det = app.frame.trace.detections
    target = int(np.argmax(det.scores.numpy()))
    app.score_slider.value = round(float(det.scores[target]) - 1e-4, 4)  # only the target box stays displayed
    assert app.visible_detections() == [target]
    centre = det.boxes[target, :3].numpy().astype(np.float64)
    _look(app, centre, (-4.0, 0.0, 4.0))  # the box fills the middle of the view
    _settled_shot(page)
    box = page.locator("canvas").first.bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    for _attempt in range(4):  # software WebGL at a few frames per second: a press can land before a redraw
        page.mouse.move(x - 5, y - 5)
        page.mouse.move(x, y, steps=3)
        time.sleep(0.3)
        page.mouse.down()
        time.sleep(0.05)
        page.mouse.up()
        try:
            _wait(lambda: app.selected is not None, 3, "the click to select a RoI")
            break
        except AssertionError:
            continue
    assert app.selected == target, "a click at the box's projected centre did not select it"
    row = int(det.roi_index[target])
    assert f"RoI row {row}" in app.roi_panel.content
    assert {h.name for h in app.layer_handles("roi")} >= {"/roi/grid/L0", "/roi/fused/L0", "/roi/box"}
    app.score_slider.value = 0.0
