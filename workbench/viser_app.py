"""The browser workbench: every stage of a detector :class:`~detector.stages.Trace` in a viser scene, with controls.

Scene tree (stable names, checked by the tests):

======================  ==============================================================================================
``/points``             input points (float32 on the wire), coloured by intensity: what the model sees
``/points_outside_fov`` the points the camera-FOV crop removed (what the model did not see), dim grey and smaller
``/voxels``             non-empty voxel centres, coloured by points per voxel
``/sparse/{1x..8x}``    active sites of x_conv1..x_conv4 (PCA→RGB of their features)
``/proposals``          RPN proposals (grey line segments)
``/detections/d{i}``    final boxes (wireframe, class colours)
``/gt``                 ground truth (thin grey line segments) when labels are known
``/tpfp``               detections matched (green) / unmatched (red) to the ground truth, thick
``/fn``                 missed ground truth (yellow), thick
``/roi/box``            the selected detection, highlighted
``/roi/grid/L{k}``      POP-Pool grid points of the selected RoI, level k, coloured by pooled-feature norm
``/roi/fused/L{k}``     the same points coloured by the norm of POP-Fuse's output
``/fp_focus``           the false positive the FP browser points at
``/heading/{layer}``    the heading marks of the boxes of a line layer (``gt``, ``tpfp``, ``fn``, ``proposals``)
======================  ==============================================================================================

What is drawn, and in which colours, comes from :class:`workbench.scene.FrameView` (the Rerun recording of
``workbench.inspect`` draws the same view); the layer names, point sizes, camera and legend from
:mod:`workbench.viser_layers`; this module adds the interaction. Line layers carry a heading mark per box.

The app opens as the Rerun view does: dark theme (the colour table is made for a dark background: the missed-ground-
truth yellow vanishes on white), the chase camera of :func:`workbench.viser_layers.chase_pose` on the first frame
(every new client, and viser's "Reset View"), and for a labelled first frame each detection drawn once, in its
TP / FP colour (the class-coloured boxes off). A click in the 3D view selects the detection box its ray meets first
among those drawn, in either colouring (viser's scene-level ``on_click`` and :func:`detector.boxes.ray_box_distances`).
Frames, model and labels come from :mod:`workbench.session`.

GUI: one visibility checkbox per layer (labelled with its display name; sets ``handle.visible``), the frame's
TP / FP / FN counts, a score-threshold slider and class dropdown that show/hide the detection boxes live, a frame
slider with play/pause (directories and datasets), a markdown panel with the selected box's DADCS numbers, the BEV
feature map and RPN heat map as images, an FP browser (previous/next over a false-positive table, jumping to the
frame and highlighting the box), and the colour legend (swatches).

From a notebook::

    from workbench.viser_app import serve
    app = serve("assets/kitti_sim/training/velodyne/000000.bin", preset="pop_rcnn_v_lite")
    app.url              # open it, or app.server.scene.show() for a static snapshot
    app.stop()
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from detector.boxes import boxes_to_viser, ray_box_distances
from detector.cli import UsageError
from detector.stages import Trace
from workbench.process import check_bindable, free_port, parse_host, url_host
from workbench.scene import FOCUS_COLOR, SELECTED_COLOR, BoxLayer, FrameView, PointLayer, grid_layers
from workbench.session import FrameInput, FrameLabels, Session, open_model, resolve_frames
from workbench.viser_layers import (
    LAYER_LABELS,
    LAYERS,
    box_segments,
    camera_picture,
    fp_table_from_predictions,
    headings,
    legend_html,
    open_on,
    point_style,
    segments,
    status_markdown,
)

if TYPE_CHECKING:
    import pandas as pd
    import viser

__all__ = [
    "LAYERS",
    "ViewFrame",
    "WorkbenchApp",
    "box_segments",
    "fp_table_from_predictions",
    "serve",
    "start_server",
]

_CLICK_HINT = "Click a detection box (class colours or TP / FP) to select its RoI."
_FUSED_LIFT = np.float32([0, 0, 0.02])
"""POP-Fuse points sit this far above the grid points they share positions with, so both stay visible."""


@dataclass(frozen=True)
class ViewFrame:
    """One frame to show: name, detector trace, optional labels with TP/FP status, the points the model did not see."""

    name: str
    trace: Trace
    labels: FrameLabels | None = None
    outside: np.ndarray | None = None
    source: FrameInput | None = None
    """Its files: the camera image (``image_2``) and calibration, when there are."""


#: Debian's Chromium and the launch flags for headless use on a machine with no display and no network
#: (VISUALIZATION.md §6); Playwright drives it with ``executable_path``, it never downloads a browser.
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


def start_server(host: str = "127.0.0.1", port: int | None = None) -> viser.ViserServer:
    """A viser server on ``host`` (127.0.0.1 by default, not viser's all-interfaces default; IPv6 works) and a free
    port unless one is given.

    The address and port are bound once first (:func:`workbench.process.check_bindable`), because viser itself moves
    on to the next port when one is busy and waits forever when none can be bound (an address that is not this
    machine's); a server that still ends up elsewhere is stopped.

    Raises:
        UsageError: one line: the port is in use, the address is not one of this machine's, ...
    """
    import viser  # optional heavy dependency: only the browser workbench needs it

    host = parse_host(host)
    if port is None:
        port = free_port(host)
    else:
        check_bindable(host, port)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    if server.get_port() != port:  # lost a race for the port: viser took the next one
        bound = server.get_port()
        server.stop()
        raise UsageError(f"--port {port}: the port was taken by another program meanwhile (viser moved to {bound})")
    return server


class WorkbenchApp:
    """The viser workbench over a sequence of frames (see the module docstring for the scene and the GUI).

    Args:
        server: the viser server to draw into (see :func:`start_server`).
        load_frame: ``i -> ViewFrame`` for ``i`` in ``[0, num_frames)``; called when the frame slider moves.
        num_frames: frames available.
        class_names: the model's classes (label ``k`` is ``class_names[k - 1]``).
        fp_table: optional false-positive table (:func:`workbench.analysis.false_positives.false_positive_table`
            columns ``frame``, ``category``, ``score``, ``error_type``, ``x`` ... ``heading``) for the FP browser.
        frame_names: name of each frame (to find the frame of an FP row); default: loaded on demand.
        max_points: show at most this many input points (evenly strided), to keep software WebGL responsive.
        title: shown at the top of the GUI.
    """

    def __init__(
        self,
        server: viser.ViserServer,
        load_frame: Callable[[int], ViewFrame],
        num_frames: int,
        class_names: Sequence[str],
        *,
        fp_table: pd.DataFrame | None = None,
        frame_names: Sequence[str] | None = None,
        max_points: int | None = None,
        title: str = "POP-RCNN workbench",
    ) -> None:
        if num_frames < 1:
            raise ValueError("need at least one frame")
        self.server = server
        self.class_names = tuple(class_names)
        self.num_frames = num_frames
        self.frame_names = tuple(frame_names) if frame_names is not None else None
        self.max_points = max_points
        self.fp_table = fp_table.reset_index(drop=True) if fp_table is not None else None
        self._load = load_frame
        self._lock = threading.RLock()
        self._layers: dict[str, list[Any]] = {k: [] for k in LAYERS}
        self._det_handles: list[Any] = []
        self.frame: ViewFrame | None = None
        self.view: FrameView | None = None
        self.frame_index = self.fp_index = -1
        self.selected: int | None = None
        self._playing, self._stopped = threading.Event(), threading.Event()
        server.gui.configure_theme(dark_mode=True)  # the colour table is made for a dark background
        server.scene.set_up_direction("+z")
        self._build_gui(title)
        server.scene.on_click()(self._on_scene_click)  # clicks anywhere: picks the box under the click, if any
        self.show_frame(0)
        assert self.view is not None
        self.initial_pose = open_on(server, self.view, self.layer_boxes)
        self._player = threading.Thread(target=self._play_loop, name="workbench-play", daemon=True)
        self._player.start()

    # ------------------------------------------------------------------------------------------------------ GUI

    def _build_gui(self, title: str) -> None:
        gui = self.server.gui
        gui.add_markdown(f"**{title}**")
        with gui.add_folder("Frame"):
            self.frame_slider = gui.add_slider(
                "frame", 0, max(self.num_frames - 1, 1), 1, 0, disabled=self.num_frames < 2
            )
            self.play_button = gui.add_button("play", disabled=self.num_frames < 2)
            self.frame_info = gui.add_markdown("")
        with gui.add_folder("Detections"):
            self.score_slider = gui.add_slider("score ≥", 0.0, 1.0, 0.01, 0.0)
            self.class_dropdown = gui.add_dropdown("class", ("all", *self.class_names), initial_value="all")
            self.count_info = gui.add_markdown("")
            self.status_info = gui.add_markdown("")
        with gui.add_folder("Legend"):
            self.legend = gui.add_html("")
        with gui.add_folder("Layers"):
            self.layer_boxes = {name: gui.add_checkbox(LAYER_LABELS[name], on) for name, on in LAYERS.items()}
        with gui.add_folder("Selected RoI"):
            self.roi_panel = gui.add_markdown(_CLICK_HINT)
        with gui.add_folder("False positives", visible=self.fp_table is not None):
            n_fp = 0 if self.fp_table is None else len(self.fp_table)
            self.fp_prev = gui.add_button("previous FP", disabled=n_fp == 0)
            self.fp_next = gui.add_button("next FP", disabled=n_fp == 0)
            self.fp_panel = gui.add_markdown(f"{n_fp} false positives in the table")
        blank = np.zeros((8, 8, 3), np.uint8)
        with gui.add_folder("Camera image"):
            self.camera_image = gui.add_image(blank, label="image_2 with the boxes and points (by depth)")
        with gui.add_folder("BEV", expand_by_default=False):
            self.bev_image = gui.add_image(blank, label="BEV features (PCA)")
            self.rpn_image = gui.add_image(blank, label="RPN scores")

        self.frame_slider.on_update(lambda _: self.show_frame(int(self.frame_slider.value)))
        self.play_button.on_click(lambda _: self.toggle_play())
        self.score_slider.on_update(lambda _: self.apply_filter())
        self.class_dropdown.on_update(lambda _: self.apply_filter())
        for name, box in self.layer_boxes.items():
            box.on_update(lambda _, name=name: self._apply_layer(name))
        self.fp_next.on_click(lambda _: self.browse_fp(+1))
        self.fp_prev.on_click(lambda _: self.browse_fp(-1))

    def _apply_layer(self, name: str) -> None:
        with self._lock:
            if name == "detections":
                self.apply_filter()
                return
            on = bool(self.layer_boxes[name].value)
            for h in self._layers[name]:
                h.visible = on

    # ------------------------------------------------------------------------------------------------------ frames

    def _clear(self) -> None:
        for handles in self._layers.values():
            for h in handles:
                h.remove()
            handles.clear()
        self._det_handles = []

    def _add(self, layer: str, handle: Any) -> Any:
        handle.visible = bool(self.layer_boxes[layer].value)
        self._layers[layer].append(handle)
        return handle

    def show_frame(self, index: int) -> None:
        """Load frame ``index`` and rebuild every layer (keeps the thresholds; clears the RoI selection)."""
        with self._lock:
            if not 0 <= index < self.num_frames:
                raise IndexError(f"frame {index} outside [0, {self.num_frames})")
            if index == self.frame_index:
                return
            frame = self._load(index)
            self.frame, self.frame_index, self.selected = frame, index, None
            if int(self.frame_slider.value) != index:
                self.frame_slider.value = index  # fires on_update, which returns at once (same index)
            with self.server.atomic():
                self._clear()
                self._draw(frame)
            self.apply_filter()
            self.select_detection(None)

    def _draw(self, frame: ViewFrame) -> None:
        """Draw the :class:`FrameView` of ``frame`` (no grid pyramid: that follows a click on a detection)."""
        scene = self.server.scene
        view = self.view = FrameView.from_trace(
            frame.trace, frame.labels, self.class_names, rois=[], max_points=self.max_points, outside=frame.outside
        )
        for layer in (view.points, view.points_outside_fov, view.voxels, *view.sparse):
            self._add(layer.name, self._cloud(f"/{layer.name}", layer))
        self._lines("proposals", [view.proposals], 2.0)
        det = view.detections
        if len(det):
            pos, dims, wxyz = boxes_to_viser(torch.from_numpy(det.boxes))
            for i in range(len(det)):
                h = scene.add_box(
                    f"/detections/d{i}",
                    color=tuple(int(c) for c in det.colors[i]),
                    dimensions=dims[i],
                    wireframe=True,
                    wxyz=wxyz[i],
                    position=pos[i],
                )
                self._layers["detections"].append(h)
                self._det_handles.append(h)
        if view.gt is not None:
            self._lines("gt", [view.gt], 2.0)
        status = view.status_layers()
        if status is not None:
            self._lines("fn", [status[2]], 4.0)
        self.bev_image.image = view.bev_features.image
        picture = camera_picture(view, frame.source)
        self.camera_image.visible = picture is not None
        if picture is not None:
            self.camera_image.image = picture
        self.rpn_image.image = view.rpn_scores.image
        self.legend.content = legend_html(view.legend)
        names = "" if self.frame_names is None else f" (`{self.frame_names[self.frame_index]}`)"
        self.frame_info.content = f"frame **{self.frame_index}** / {self.num_frames}{names}: {frame.name}"

    def _cloud(self, name: str, layer: PointLayer, lift: np.ndarray | None = None) -> Any:
        """A point layer as a float32 point cloud, drawn the layer's diameter wide (:func:`point_style`)."""
        p = layer.positions if lift is None else layer.positions + lift
        size, shape = point_style(layer)
        return self.server.scene.add_point_cloud(
            name, p, layer.colors, point_size=size, point_shape=shape, precision="float32"
        )

    def _lines(self, group: str, layers: Sequence[BoxLayer], thickness: float) -> None:
        """Box layers as one node of coloured edge segments ``/{group}`` and one of their heading marks
        ``/heading/{group}``, both in layer group ``group`` (``thickness`` in screen pixels)."""
        for name, (seg, col) in ((f"/{group}", segments(layers)), (f"/heading/{group}", headings(layers))):
            h = self.server.scene.add_line_segments(name, seg, col, thickness=thickness, thickness_units="screen")
            self._add(group, h)

    # ------------------------------------------------------------------------------------------------------ filter

    def detection_mask(self) -> np.ndarray:
        """(K,) bool: detections of the current frame passing the score threshold and the class filter."""
        assert self.view is not None
        keep = self.view.numbers.scores >= float(self.score_slider.value)
        cls = self.class_dropdown.value
        if cls != "all":
            keep &= np.array([n == cls for n in self.view.numbers.names], bool).reshape(-1)
        return keep

    def visible_detections(self) -> list[int]:
        """Indices of the detection boxes whose handle is visible right now (what the browser draws)."""
        return [i for i, h in enumerate(self._det_handles) if h.visible]

    def apply_filter(self) -> None:
        """Show the detection boxes (and the TP/FP layer) that pass the score threshold and class filter."""
        with self._lock:
            if self.view is None:
                return
            keep = self.detection_mask()
            on = bool(self.layer_boxes["detections"].value)
            for h, k in zip(self._det_handles, keep, strict=True):
                h.visible = on and bool(k)
            for h in self._layers["tpfp"]:
                h.remove()
            self._layers["tpfp"].clear()
            status = self.view.status_layers(keep) if self.view is not None and len(keep) else None
            if status is not None:
                self._lines("tpfp", status[:2], 4.0)
            self.count_info.content = f"{int(keep.sum())} of {len(keep)} detections shown"
            self.status_info.content = status_markdown(self.view, keep)

    # ------------------------------------------------------------------------------------------------------ RoI

    def pick_detection(self, origin: Sequence[float], direction: Sequence[float]) -> int | None:
        """The detection whose box the ray ``origin + t · direction`` meets first among the boxes drawn now (those the
        score and class filters pass, while the class-coloured layer, or on a labelled frame the TP / FP layer, is
        on), or None."""
        with self._lock:
            if self.view is None or len(self.view.detections) == 0:
                return None
            drawn = bool(self.layer_boxes["detections"].value) or (
                bool(self.layer_boxes["tpfp"].value) and self.view.det_status is not None
            )
            if not drawn:
                return None
            t = ray_box_distances(self.view.detections.boxes, origin, direction)
            t = np.where(self.detection_mask(), t, np.inf)
            return int(np.argmin(t)) if np.isfinite(t).any() else None

    def _on_scene_click(self, event: viser.SceneClickEvent) -> None:
        index = self.pick_detection(event.ray_origin, event.ray_direction)
        if index is not None:
            self.select_detection(index)

    def select_detection(self, index: int | None) -> None:
        """Select detection ``index`` of the current frame (what a click on its box does); None clears the selection.

        Draws the POP-Pool grid levels (``/roi/grid/L{k}``) and POP-Fuse outputs (``/roi/fused/L{k}``) of its RoI, a
        highlight box, and fills the RoI panel with the box's DADCS numbers and score.
        """
        with self._lock:
            for h in self._layers["roi"]:
                h.remove()
            self._layers["roi"].clear()
            if index is None or self.view is None or self.frame is None:
                self.roi_panel.content = _CLICK_HINT
                self.selected = None
                return
            tr, view, n = self.frame.trace, self.view, self.view.numbers
            if not 0 <= index < len(view.detections):
                raise IndexError(f"detection {index} outside [0, {len(view.detections)})")
            row = int(n.roi_rows[index])
            grid, fused = grid_layers(tr, np.array([row]))
            for g, f in zip(grid, fused, strict=True):
                self._add("roi", self._cloud(f"/roi/{g.name}", g))
                self._add("roi", self._cloud(f"/roi/{f.name}", f, _FUSED_LIFT))
            pos, dims, wxyz = boxes_to_viser(torch.from_numpy(view.detections.boxes[index : index + 1]))
            box = self.server.scene.add_box(
                "/roi/box",
                color=SELECTED_COLOR,
                dimensions=dims[0] * 1.05,
                wireframe=True,
                wxyz=wxyz[0],
                position=pos[0],
            )
            self._add("roi", box)
            status = ""
            if view.det_status is not None:
                status = f"\n- vs ground truth: **{'TP' if view.det_status[index] >= 0 else 'FP'}**"
            self.roi_panel.content = (
                f"**detection {index}** ({n.names[index]}), RoI row {row}\n\n"
                f"- score: **{float(n.scores[index]):.3f}** (logit {float(n.logits[index]):.3f})\n"
                f"- points in box: **{int(n.num_points[index])}**\n"
                f"- distance: **{float(n.distance[index]):.1f} m**\n"
                f"- density feature: {', '.join(f'{v:.3f}' for v in n.density[index]) or '-'}\n"
                f"- grid levels: {', '.join(f'{lv.source} {lv.grid_shape}' for lv in tr.grid.levels)}" + status
            )
            self.selected = index  # last: a reader polling ``selected`` sees the layers and panel complete

    # ------------------------------------------------------------------------------------------------------ FP mode

    def browse_fp(self, step: int) -> int:
        """Move the FP browser by ``step`` rows of the FP table: jump to that row's frame and highlight its box.

        Returns:
            The table row now shown (-1 without a table or rows).
        """
        with self._lock:
            if self.fp_table is None or len(self.fp_table) == 0:
                return -1
            self.fp_index = (self.fp_index + step) % len(self.fp_table)
            row = self.fp_table.iloc[self.fp_index]
            frame_id = str(row["frame"])
            if self.frame_names is not None and frame_id in self.frame_names:
                self.show_frame(self.frame_names.index(frame_id))
            for h in self._layers["fp_focus"]:
                h.remove()
            self._layers["fp_focus"].clear()
            box = torch.tensor([[float(row[c]) for c in ("x", "y", "z", "dx", "dy", "dz", "heading")]])
            pos, dims, wxyz = boxes_to_viser(box)
            self._add(
                "fp_focus",
                self.server.scene.add_box(
                    "/fp_focus",
                    color=FOCUS_COLOR,
                    dimensions=dims[0] * 1.1,
                    wireframe=True,
                    wxyz=wxyz[0],
                    position=pos[0],
                ),
            )
            for client in self.server.get_clients().values():
                client.camera.look_at = pos[0].astype(np.float64)
                client.camera.position = (pos[0] + np.array([-12.0, 0.0, 10.0])).astype(np.float64)
            self.fp_panel.content = (
                f"FP **{self.fp_index + 1}** / {len(self.fp_table)}: frame `{frame_id}`, {row['category']} "
                f"score {float(row['score']):.3f}, **{row['error_type']}**"
                + (f", best IoU {float(row['best_iou']):.2f}" if "best_iou" in row else "")
            )
            return self.fp_index

    # ------------------------------------------------------------------------------------------------------ play

    def toggle_play(self) -> bool:
        """Start/stop advancing the frame slider once a second; returns whether it is playing now."""
        if self._playing.is_set():
            self._playing.clear()
        else:
            self._playing.set()
        self.play_button.label = "pause" if self._playing.is_set() else "play"
        return self._playing.is_set()

    def _play_loop(self) -> None:
        while not self._stopped.is_set():
            if self._playing.wait(timeout=0.5) and not self._stopped.is_set():
                try:
                    self.show_frame((self.frame_index + 1) % self.num_frames)
                except Exception as e:  # a frame that fails to load stops the player, visibly, not the server
                    self._playing.clear()
                    self.play_button.label = "play"
                    self.frame_info.content = f"playing stopped: {type(e).__name__}: {str(e)[:200]}"
                self._stopped.wait(1.0)

    # ------------------------------------------------------------------------------------------------------ misc

    @property
    def url(self) -> str:
        """Where to open the app (a server bound to all interfaces is opened through loopback; IPv6 in brackets)."""
        return f"http://{url_host(self.server.get_host())}:{self.server.get_port()}"

    def layer_handles(self, name: str) -> list[Any]:
        """Scene handles of a layer group (see :data:`LAYERS`)."""
        return list(self._layers[name])

    def stop(self) -> None:
        """Stop playing and shut the server down (closes the port)."""
        self._stopped.set()
        self._playing.set()
        self._player.join(timeout=5)
        self.server.stop()


def serve(
    target: str | Sequence[ViewFrame],
    *,
    checkpoint: str | None = None,
    preset: str | None = None,
    openpcdet_cfg: str | None = None,
    cfg_root: str | None = None,
    overrides: Sequence[str] = (),
    predictions: str | None = None,
    host: str = "127.0.0.1",
    port: int | None = None,
    class_names: Sequence[str] | None = None,
    max_points: int | None = 120_000,
    device: str = "cpu",
    split: str = "val",
) -> WorkbenchApp:
    """Start the workbench and return it (``app.server`` is the viser server, ``app.url`` where to open it).

    Args:
        target: a point file, folder of point files or KITTI dataset root (the detector runs here, frame by frame,
            with its trace), or ready :class:`ViewFrame` objects (then ``class_names`` is required).
        checkpoint: model checkpoint (see :func:`workbench.session.resolve_model`).
        preset: preset name (untrained weights), or with ``checkpoint`` the architecture to load into.
        openpcdet_cfg: the model yaml of an OpenPCDet ``checkpoint`` (``.pth``).
        cfg_root: OpenPCDet's ``tools/`` folder for that yaml's ``_BASE_CONFIG_``.
        overrides: ``--set`` items changing the model's config (:func:`detector.checkpoint.with_overrides`).
        predictions: folder of KITTI result files ``<id>.txt``: their false positives (against the frames' labels)
            feed the FP browser.
        host: address to bind (127.0.0.1 by default).
        port: port (a free one by default).
        class_names: classes of ready-made frames.
        max_points: input points shown per frame at most.
        device: where the detector runs.
        split: ImageSets split of a dataset root.
    """
    if not isinstance(target, str):
        frames = list(target)
        if class_names is None:
            raise ValueError("class_names is required with ready-made frames")
        server = start_server(host, port)
        return WorkbenchApp(
            server,
            frames.__getitem__,
            len(frames),
            class_names,
            frame_names=[f.name for f in frames],
            max_points=max_points,
        )
    inputs = resolve_frames(target, split=split)
    model = open_model(
        checkpoint, preset, device=device, openpcdet_cfg=openpcdet_cfg, cfg_root=cfg_root, overrides=overrides
    )
    session = Session(tuple(inputs), model)

    @lru_cache(maxsize=4)
    def load(i: int) -> ViewFrame:
        d = session.detect(i)
        if d.note:
            print(f"note: {d.note}", file=sys.stderr)
        return ViewFrame(d.name, d.trace, d.labels, d.outside, inputs[i])

    fp = fp_table_from_predictions(inputs, predictions) if predictions else None
    server = start_server(host, port)
    try:
        return WorkbenchApp(
            server,
            load,
            len(inputs),
            session.class_names,
            fp_table=fp,
            frame_names=session.frame_names(),
            max_points=max_points,
            title=f"POP-RCNN workbench — {model.cfg.name}",
        )
    except BaseException:
        server.stop()
        raise
