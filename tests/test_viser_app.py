"""workbench.viser_app / workbench.serve, server side (no browser): layers, filters, RoI selection, binding, CLI."""

from __future__ import annotations

import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import psutil
import pytest
import torch
from conftest import ipv6_loopback, serve_in_thread, tiny_config

from workbench.scene import GT_COLOR, LAYER_NAMES, POINT_SIZE, STATUS_COLORS, FrameView
from workbench.viser_app import LAYERS, ViewFrame, WorkbenchApp, box_segments, start_server
from workbench.viser_layers import CHASE_FOV, DEFAULT_EXTENT, LAYER_LABELS, chase_pose, line_colors, status_counts


@pytest.fixture(scope="module")
def tiny_model():
    """The conftest tiny POP-RCNN-V (every stage), untrained, all scores kept."""
    from detector.model import PopRcnn

    torch.manual_seed(0)
    return PopRcnn(tiny_config(score_thresh=0.0)).eval()


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory: pytest.TempPathFactory, sim_frame) -> Path:
    """The simulated KITTI frame 0 written in KITTI layout (points, labels, calibration)."""
    from detector.data.sim.writer import write_frame

    root = tmp_path_factory.mktemp("kitti")
    write_frame(root, sim_frame)
    return root


@pytest.fixture(scope="module")
def view_frame(tiny_model, kitti_root: Path, sim_frame) -> ViewFrame:
    """The simulated frame through the tiny model, with ground truth and TP/FP status."""
    from workbench.session import frame_labels, resolve_frames

    fr = resolve_frames(
        str(kitti_root / "training" / "velodyne" / f"{sim_frame.frame_id}.bin"),
        labels=None,
        calib=None,
        split="val",
        ids=None,
    )[0]
    out = tiny_model.detect(sim_frame.points, trace=True)
    assert len(out.detections) >= 2, "the test needs at least two detections"
    return ViewFrame(fr.name, out.trace, frame_labels(fr, out.detections, tiny_model.cfg.class_names))


@pytest.fixture()
def app(tiny_model, view_frame: ViewFrame):
    a = WorkbenchApp(start_server(), [view_frame].__getitem__, 1, tiny_model.cfg.class_names, max_points=20000)
    yield a
    a.stop()


def _scene_messages(app: WorkbenchApp) -> list[dict]:
    """The scene state a newly connecting client would receive (viser's scene serializer, before encoding)."""
    ser = app.server.get_scene_serializer()
    return [d for _, d in ser._messages]


def test_layers_exist_points_float32(app: WorkbenchApp, view_frame: ViewFrame) -> None:
    msgs = _scene_messages(app)
    names = {d.get("name") for d in msgs}
    for expected in ("/points", "/voxels", "/sparse/1x", "/sparse/8x", "/proposals", "/gt", "/detections/d0"):
        assert expected in names, expected
    pc = next(d for d in msgs if d.get("name") == "/points" and d["type"] == "PointCloudMessage")
    assert pc["props"]["precision"] == "float32"
    assert app.layer_handles("points")[0].points.dtype == np.float32
    assert app.layer_handles("points")[0].points.shape == (20000, 3)
    n_det = len(view_frame.trace.detections)
    assert len(app.layer_handles("detections")) == n_det
    assert app.bev_image.image.shape[2] == 3 and app.rpn_image.image.shape[2] == 3
    assert set(app.layer_boxes) == set(LAYERS)


def test_layer_checkbox_sets_visibility(app: WorkbenchApp) -> None:
    voxels = app.layer_handles("voxels")[0]
    assert not voxels.visible
    app.layer_boxes["voxels"].value = True  # fires on_update, as a browser change would
    assert voxels.visible
    app.layer_boxes["points"].value = False
    assert not app.layer_handles("points")[0].visible
    app.layer_boxes["detections"].value = False
    assert app.visible_detections() == []
    app.layer_boxes["detections"].value = True
    assert len(app.visible_detections()) == len(app.layer_handles("detections"))


def test_score_slider_and_class_filter(app: WorkbenchApp, view_frame: ViewFrame) -> None:
    scores = view_frame.trace.detections.scores.numpy()
    app.layer_boxes["detections"].value = True  # off by default on a labelled frame (the TP / FP layer draws them)
    assert len(app.visible_detections()) == len(scores)
    thr = float(np.sort(scores)[-2])  # keeps the best two (scores are distinct)
    app.score_slider.value = round(thr - 1e-4, 4)
    expected = [i for i, s in enumerate(scores) if s >= app.score_slider.value]
    assert app.visible_detections() == expected and len(expected) < len(scores)
    assert f"{len(expected)} of {len(scores)}" in app.count_info.content
    app.score_slider.value = 0.0
    app.class_dropdown.value = "Pedestrian"
    labels = view_frame.trace.detections.labels.numpy()
    assert app.visible_detections() == [i for i, lb in enumerate(labels) if lb == 2]
    app.class_dropdown.value = "all"
    assert len(app.visible_detections()) == len(scores)


def _click(app: WorkbenchApp, origin: tuple, direction: tuple) -> None:
    """What viser does with a browser's click in the 3D view (a ``ScenePointerMessage``): its scene-level click
    callbacks get the click's ray."""
    import viser

    (entry,) = [e for e in app.server.scene._scene_pointer_cb if e.event_type == "click"]
    event = viser.SceneClickEvent(None, 0, origin, direction, (0.5, 0.5), None)  # type: ignore[arg-type]
    entry.callback(event)


def test_click_selects_roi(app: WorkbenchApp, view_frame: ViewFrame) -> None:
    from detector.boxes import ray_box_distances

    det = view_frame.trace.detections
    boxes = det.boxes.numpy().astype(np.float64)
    down = (0.0, 0.0, -1.0)

    def above(i: int) -> tuple[float, ...]:  # 30 m above box i's centre
        return tuple(boxes[i, :3] + [0.0, 0.0, 30.0])

    def top_under(i: int, among: np.ndarray) -> int | None:  # the first of ``among`` a ray straight down meets
        t = np.where(among, ray_box_distances(boxes, above(i), down), np.inf)
        return int(np.argmin(t)) if np.isfinite(t).any() else None

    everything = np.ones(len(boxes), bool)
    app.layer_boxes["tpfp"].value, app.layer_boxes["detections"].value = True, False  # a labelled frame's default
    _click(app, (0.0, 0.0, 30.0), (1.0, 0.0, 0.0))  # into the sky: nothing selected
    assert app.selected is None
    app.layer_boxes["tpfp"].value = False  # neither layer drawn: a click on a hidden box selects nothing
    _click(app, above(1), down)
    assert app.selected is None
    app.layer_boxes["tpfp"].value = True  # the TP / FP boxes are clickable as the class-coloured ones are
    _click(app, above(1), down)
    assert app.selected == top_under(1, everything) is not None
    app.select_detection(None)
    best = int(det.scores.argmax())
    app.score_slider.value = round(float(det.scores[best]) - 1e-4, 4)  # only the best box drawn
    other = next(i for i in range(len(boxes)) if top_under(i, everything) != best)
    _click(app, above(other), down)
    assert app.selected == top_under(other, np.arange(len(boxes)) == best)  # never a box filtered away
    app.score_slider.value = 0.0
    app.layer_boxes["tpfp"].value, app.layer_boxes["detections"].value = False, True
    app.select_detection(1)
    assert app.selected == 1
    tr = view_frame.trace
    row = int(tr.detections.roi_index[1])
    names = {h.name for h in app.layer_handles("roi")}
    for k in range(len(tr.grid.levels)):
        assert {f"/roi/grid/L{k}", f"/roi/fused/L{k}"} <= names
    grid0 = next(h for h in app.layer_handles("roi") if h.name == "/roi/grid/L0")
    np.testing.assert_allclose(grid0.points, tr.grid.levels[0].points[row].numpy(), atol=1e-5)
    panel = app.roi_panel.content
    assert f"RoI row {row}" in panel
    assert f"{float(tr.detections.scores[1]):.3f}" in panel
    assert f"points in box: **{int(tr.density.num_points[row])}**" in panel
    assert f"{float(tr.density.distance[row]):.1f} m" in panel
    app.select_detection(None)
    assert app.layer_handles("roi") == [] and app.selected is None


def test_tpfp_layer_and_fp_browser(tiny_model, view_frame: ViewFrame) -> None:
    import pandas as pd

    lab = view_frame.labels
    assert lab is not None and lab.pred_status is not None
    det = view_frame.trace.detections
    fp = np.flatnonzero(lab.pred_status < 0)
    assert fp.size, "the untrained model should give at least one false positive"
    b = det.boxes.numpy()
    table = pd.DataFrame(
        {
            "frame": [view_frame.name, "other"],
            "category": ["Car", "Car"],
            "score": [0.9, 0.5],
            "error_type": ["Bkg", "Loc"],
            **{c: [b[fp[0], j], 1.0] for j, c in enumerate(("x", "y", "z", "dx", "dy", "dz"))},
            "heading": [b[fp[0], 6], 0.0],
        }
    )
    frames = [view_frame, ViewFrame("other", view_frame.trace, None)]
    app = WorkbenchApp(
        start_server(),
        frames.__getitem__,
        2,
        tiny_model.cfg.class_names,
        fp_table=table,
        frame_names=[f.name for f in frames],
        max_points=5000,
    )
    try:
        app.layer_boxes["tpfp"].value = True
        seg = app.layer_handles("tpfp")[0]
        assert seg.points.shape == (12 * len(det), 2, 3)
        heading = app.layer_handles("tpfp")[1]  # a mark from each box's centre to its front face
        assert heading.name == "/heading/tpfp" and heading.points.shape == (len(det), 2, 3)
        np.testing.assert_allclose(np.sort(heading.points[:, 0, 0]), np.sort(b[:, 0]), atol=1e-5)
        app.layer_boxes["tpfp"].value = False
        assert not heading.visible and not seg.visible
        app.layer_boxes["tpfp"].value = True
        assert app.browse_fp(+1) == 0 and app.frame_index == 0
        focus = app.layer_handles("fp_focus")[0]
        np.testing.assert_allclose(focus.position, b[fp[0], :3], atol=1e-5)
        assert "FP **1** / 2" in app.fp_panel.content and "Bkg" in app.fp_panel.content
        assert app.browse_fp(+1) == 1 and app.frame_index == 1  # jumped to the other frame
        assert int(app.frame_slider.value) == 1 and app.layer_handles("tpfp") == []  # no labels there
        assert app.browse_fp(+1) == 0 and app.frame_index == 0  # wraps around
        app.frame_slider.value = 1  # the frame slider loads the frame
        assert app.frame_index == 1
        assert app.toggle_play() and app.play_button.label == "pause"
        deadline = time.time() + 5
        while app.frame_index == 1 and time.time() < deadline:
            time.sleep(0.05)
        assert app.frame_index == 0  # advanced by the player
        assert not app.toggle_play()
    finally:
        app.stop()


def _listen_addrs(port: int) -> set[str]:
    conns = psutil.net_connections("tcp")
    return {c.laddr.ip for c in conns if c.status == psutil.CONN_LISTEN and c.laddr.port == port}


def test_binds_localhost_free_port_and_two_side_by_side(tiny_model, view_frame: ViewFrame) -> None:
    a = WorkbenchApp(start_server(), [view_frame].__getitem__, 1, tiny_model.cfg.class_names, max_points=2000)
    b = WorkbenchApp(start_server(), [view_frame].__getitem__, 1, tiny_model.cfg.class_names, max_points=2000)
    try:
        pa, pb = a.server.get_port(), b.server.get_port()
        assert pa != pb
        for app, port in ((a, pa), (b, pb)):
            assert _listen_addrs(port) == {"127.0.0.1"}
            assert app.url == f"http://127.0.0.1:{port}"
            with urllib.request.urlopen(app.url, timeout=10) as r:
                assert r.status == 200 and b"<html" in r.read(4096).lower()
    finally:
        a.stop()
        b.stop()
    assert not _listen_addrs(pa) and not _listen_addrs(pb)  # stop() closes the ports


def test_box_segments_edges() -> None:
    seg = box_segments(torch.tensor([[1.0, 2.0, 3.0, 4.0, 2.0, 1.0, 0.0]]))
    assert seg.shape == (12, 2, 3) and seg.dtype == np.float32
    lengths = np.sort(np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1))
    np.testing.assert_allclose(lengths, [1] * 4 + [2] * 4 + [4] * 4, atol=1e-6)


def _write_predictions(path: Path, frame) -> np.ndarray:
    """KITTI results for ``frame``: one ground-truth car exactly (a TP) and a copy 30 m to the side (an FP);
    returns the FP box."""
    from detector.data.io import write_label
    from detector.data.kitti import labels_to_lidar
    from detector.data.predictions import detections_to_kitti

    gt = labels_to_lidar(frame.objects, frame.calib)
    car = gt.boxes[list(gt.names).index("Car")][None].astype(np.float64)
    shifted = car.copy()
    shifted[:, 1] += 30.0  # far from any object: a background false positive
    boxes = np.concatenate([car, shifted])
    write_label(path, detections_to_kitti(boxes, np.array([0.9, 0.8]), ["Car", "Car"], frame.calib))
    return shifted[0]


def test_serve_cli_runs_and_stops(tmp_path: Path, tiny_model, kitti_root: Path, sim_frame, capsys) -> None:
    from detector.checkpoint import save_checkpoint
    from detector.data.kitti import KittiDataset

    ckpt = save_checkpoint(tiny_model, tmp_path / "tiny.safetensors")
    frame = KittiDataset(kitti_root, split="all", part="training").frame(sim_frame.frame_id)
    preds = tmp_path / "preds"
    preds.mkdir()
    _write_predictions(preds / f"{sim_frame.frame_id}.txt", frame)
    argv = [str(kitti_root), "--split", "all", "--checkpoint", str(ckpt), "--predictions", str(preds)]
    with serve_in_thread([*argv, "--max-points", "3000"], capsys) as (url, rc):
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=60) as r:
            assert r.status == 200
    assert rc == [0]
    port = int(url.rsplit(":", 1)[1])
    assert not _listen_addrs(port)


def test_fp_table_from_predictions(tmp_path: Path, kitti_root: Path, sim_frame) -> None:
    from detector.data.kitti import KittiDataset
    from workbench.session import resolve_frames
    from workbench.viser_app import fp_table_from_predictions

    frame = KittiDataset(kitti_root, split="all", part="training").frame(sim_frame.frame_id)
    shifted = _write_predictions(tmp_path / f"{sim_frame.frame_id}.txt", frame)
    inputs = resolve_frames(str(kitti_root), labels=None, calib=None, split="all", ids=None)
    table = fp_table_from_predictions(inputs, str(tmp_path))
    assert len(table) == 1
    assert table.loc[0, "frame"] == sim_frame.frame_id and table.loc[0, "error_type"] == "Bkg"
    np.testing.assert_allclose(table.loc[0, "y"], shifted[1], atol=0.05)


def test_serve_cli_bad_input(capsys) -> None:
    from workbench.serve import main

    assert main(["/no/such/frame.bin"]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["x.bin", "--port", "nope", "--bogus"])
    assert e.value.code == 2
    assert main(["/no/such/frame.bin", "--port", "99999"]) == 2


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_serve_cli_device_cuda_without_cuda(kitti_root: Path, sim_frame, capsys) -> None:
    from workbench.serve import main

    frame = kitti_root / "training" / "velodyne" / f"{sim_frame.frame_id}.bin"
    assert main([str(frame), "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "CUDA is not available" in err[0] and "checkpoint" not in err[0], err


def test_serve_process_ctrl_c_shuts_down_cleanly(tmp_path: Path, tiny_model, kitti_root: Path, sim_frame) -> None:
    import queue
    import signal
    import subprocess
    import sys

    from detector.checkpoint import save_checkpoint

    ckpt = save_checkpoint(tiny_model, tmp_path / "tiny.safetensors")
    frame = kitti_root / "training" / "velodyne" / f"{sim_frame.frame_id}.bin"
    proc = subprocess.Popen(
        [sys.executable, "-m", "workbench.serve", str(frame), "--checkpoint", str(ckpt), "--max-points", "2000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        lines: queue.Queue[str | None] = queue.Queue()  # read in a thread: a silent process cannot block the test
        threading.Thread(target=lambda: [*map(lines.put, proc.stdout), lines.put(None)], daemon=True).start()
        url = None
        deadline = time.monotonic() + 300  # generous: a loaded machine is slow
        while url is None and time.monotonic() < deadline:
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                continue
            if line is None:
                break
            if line.startswith("serving the workbench at "):  # the viser banner first, then our line
                url = line.split()[4]
        assert url is not None, proc.poll()
        port = int(url.rsplit(":", 1)[1])
        assert _listen_addrs(port) == {"127.0.0.1"}
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        assert proc.wait(timeout=300) == 0
        assert "stopping the server" in (proc.stderr.read() if proc.stderr else "")
        assert not _listen_addrs(port)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_start_server_refuses_a_busy_port(tiny_model, view_frame: ViewFrame) -> None:
    """viser itself would move on to the next port, silently; the workbench says so instead."""
    import socket

    from detector.cli import UsageError

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        busy = held.getsockname()[1]
        with pytest.raises(UsageError, match=f"--port {busy}: the port is already in use"):
            server = start_server(port=busy)
            server.stop()  # only reached when the check is missing
        assert not _listen_addrs(busy + 1)  # nothing was started on the next port either


@pytest.mark.skipif(not ipv6_loopback(), reason="no IPv6 loopback on this machine")
def test_ipv6_loopback_url_is_bracketed(tiny_model, view_frame: ViewFrame) -> None:
    app = WorkbenchApp(start_server("::1"), [view_frame].__getitem__, 1, tiny_model.cfg.class_names, max_points=500)
    try:
        port = app.server.get_port()
        assert app.url == f"http://[::1]:{port}"
        assert _listen_addrs(port) == {"::1"}
        with urllib.request.urlopen(app.url, timeout=60) as r:
            assert r.status == 200
    finally:
        app.stop()
    assert not _listen_addrs(port)


def test_serve_ready_frames_for_notebooks(tiny_model, view_frame: ViewFrame) -> None:
    from workbench.viser_app import serve

    with pytest.raises(ValueError, match="class_names"):
        serve([view_frame])
    app = serve([view_frame, view_frame], class_names=tiny_model.cfg.class_names, max_points=1000)
    try:
        assert app.url.startswith("http://127.0.0.1:") and app.server.get_host() == "127.0.0.1"
        assert app.num_frames == 2 and not app.frame_slider.disabled
        assert app.layer_handles("points")[0].points.shape == (1000, 3)
    finally:
        app.stop()


def _project(pose, pts: np.ndarray, fov_y: float, aspect: float) -> np.ndarray:
    """(N, 3) world points -> (N, 3): normalised image x, y (in [-1, 1] inside the view) and depth along the view."""
    position, look_at, up = (np.asarray(v, np.float64) for v in pose)
    f = look_at - position
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    d = np.asarray(pts, np.float64) - position
    depth = d @ f
    t = np.tan(fov_y / 2)
    return np.stack([(d @ r) / (depth * t * aspect), (d @ u) / (depth * t), depth], axis=1)


def test_opens_on_a_chase_view_framing_the_boxes(app: WorkbenchApp, view_frame: ViewFrame) -> None:
    view = app.view
    assert view is not None and view.gt is not None and len(view.detections) >= 2
    position, look_at, up = pose = chase_pose(view)
    assert up == (0.0, 0.0, 1.0)
    assert app.initial_pose == pose
    cam = app.server.initial_camera  # what every new client opens on ("Reset View" too)
    np.testing.assert_allclose(cam.position, position)
    np.testing.assert_allclose(cam.look_at, look_at)
    np.testing.assert_allclose(cam.up, (0, 0, 1))
    assert look_at[0] > 5.0 and position[0] < look_at[0]  # aimed ahead of the sensor, from behind it
    assert position[2] > look_at[2] + 5.0  # and from above
    pts = view.points.positions
    assert abs(look_at[2] - float(np.median(pts[pts[:, 0] > 0, 2]))) < 0.01  # on the ground ahead
    # the boxes in view in the initial field of view, on a 16:9 page (the screenshot's)
    assert cam.fov == pytest.approx(CHASE_FOV) and np.degrees(CHASE_FOV) < 75.0  # narrower than viser's default
    centres = np.concatenate([view.detections.boxes[:, :3], view.gt.boxes[:, :3]])
    img = _project(pose, centres, CHASE_FOV, 16 / 9)
    assert (img[:, 2] > 1.0).all(), "a box behind the camera"
    inside = (np.abs(img[:, :2]) <= 1.0).all(axis=1)
    assert inside[len(view.detections) :].all(), "a ground-truth box outside the initial view"
    assert inside.mean() >= 0.9, f"only {inside.mean():.0%} of the box centres in the initial view"
    # the camera looks down by 20-40°
    f = np.subtract(look_at, position)
    assert 20 < np.degrees(np.arctan2(-f[2], np.hypot(f[0], f[1]))) < 40
    # the sensor ring (points within 5 m) fills little of the view: the camera is far outside it
    assert np.linalg.norm(position) > 10.0


def test_chase_pose_without_a_view_frames_the_forward_range() -> None:
    position, look_at, up = chase_pose(None)
    (x0, y0), (x1, y1), ground = DEFAULT_EXTENT
    assert look_at == (x0 + 0.4 * (x1 - x0), (y0 + y1) / 2, ground) and up == (0.0, 0.0, 1.0)
    assert position[0] < 0 < position[2] and position[1] == look_at[1]


def test_layer_names_defaults_legend_and_counts(app: WorkbenchApp, view_frame: ViewFrame) -> None:
    labels = {k: box.label for k, box in app.layer_boxes.items()}
    assert labels == LAYER_LABELS
    assert labels["points"] == LAYER_NAMES["points"] and labels["gt"] == LAYER_NAMES["gt"]
    assert labels["points_outside_fov"] == LAYER_NAMES["points_outside_fov"]
    assert labels["tpfp"].startswith("TP / FP") and labels["fn"].startswith("FN")
    assert not {"tpfp", "fp_focus", "roi", "points_outside_fov"} & set(labels.values())  # no internal id shown
    # labelled frame: each detection drawn once, in its TP / FP colour; the class-coloured boxes off
    assert app.layer_boxes["tpfp"].value and not app.layer_boxes["detections"].value
    assert app.layer_boxes["gt"].value and app.layer_boxes["fn"].value
    tpfp = app.layer_handles("tpfp")
    assert len(tpfp) == 2 and tpfp[0].visible and tpfp[1].visible  # the boxes and their heading marks
    assert app.visible_detections() == []
    colours = {tuple(c) for c in tpfp[0].colors.reshape(-1, 3)}
    status = {tuple(int(v) for v in line_colors(np.array(STATUS_COLORS[k]))) for k in ("tp", "fp")}
    assert colours <= status and colours
    st = view_frame.labels.pred_status
    n_fn = int((view_frame.labels.gt_status == -1).sum())
    counts = status_counts(app.view)
    assert counts == {"TP": int((st >= 0).sum()), "FP": int((st < 0).sum()), "FN": n_fn}
    assert all(f"{k} **{v}**" in app.status_info.content for k, v in counts.items())
    # the legend: a swatch per entry in its colour, with the name
    legend = app.legend.content
    assert legend.count("background:#") == len(app.view.legend)
    assert "background:#{:02x}{:02x}{:02x}".format(*GT_COLOR) in legend and "ground truth" in legend
    for k in ("TP", "FP", "FN", "Car"):
        assert f"{k}</" in legend or f"{k} <" in legend, k
    assert "`#" not in legend  # no bare hex codes
    # points drawn small and round: viser's point_size is half the diameter
    pc = app.layer_handles("points")[0]
    assert pc.point_size == pytest.approx(POINT_SIZE / 2) and pc.point_shape == "circle"
    assert app.layer_handles("voxels")[0].point_shape == "square"


def test_unlabelled_frame_draws_class_colours(tiny_model, view_frame: ViewFrame) -> None:
    app = WorkbenchApp(
        start_server(),
        [ViewFrame("x", view_frame.trace)].__getitem__,
        1,
        tiny_model.cfg.class_names,
        max_points=2000,
    )
    try:
        assert app.layer_boxes["detections"].value and not app.layer_boxes["tpfp"].value
        assert len(app.visible_detections()) == len(view_frame.trace.detections)
        assert app.layer_handles("tpfp") == [] and "no labels" in app.status_info.content
        view = FrameView.from_trace(view_frame.trace, None, tiny_model.cfg.class_names)
        np.testing.assert_allclose(app.server.initial_camera.look_at, chase_pose(view)[1], atol=0.5)
    finally:
        app.stop()


def test_line_colors_undo_viser_linear_treatment() -> None:
    """viser shows a line colour c as srgb_encode(c / 255): the values sent must decode back to the wanted sRGB."""
    want = np.array([(240, 30, 30), (170, 170, 170), (40, 220, 70), (0, 0, 0), (255, 255, 255)], np.uint8)
    sent = line_colors(want).astype(np.float64) / 255
    shown = np.where(sent <= 0.0031308, 12.92 * sent, 1.055 * sent ** (1 / 2.4) - 0.055) * 255
    np.testing.assert_allclose(shown, want, atol=8)  # uint8 rounding of dark linear values
    assert line_colors(np.array([240, 30, 30]))[1] < 5  # dark channels go darker, not unchanged
