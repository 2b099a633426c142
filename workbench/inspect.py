"""``python -m workbench.inspect FRAME``: run the detector on a frame and log every stage of it to Rerun.

FRAME is a point file (anything :func:`detector.data.io.read_points` reads), a directory of point files (one step per
frame on the ``frame`` timeline), or a KITTI dataset root (``--split``/``--ids``). Labels and calibration next to a
frame in KITTI layout are found automatically; then ground truth and TP/FP/FN colouring are logged too.

Outputs: ``--rerun-save out.rrd`` (default: ``<frame>.rrd`` in the current folder), ``--rerun-spawn`` (native viewer),
``--rerun-connect URL`` (a running viewer), ``--rerun-serve`` (a web viewer on 127.0.0.1 and a free port unless
``--host``/``--port`` say otherwise). ``--screenshot out.png`` renders the recording with Rerun's headless viewer.

Every argument, output path, port and URL is checked before any work (one line, exit status 2): a busy ``--port`` is
refused, not shared with another program's viewer. Servers and viewers run as child processes
(:class:`workbench.process.ChildServer`): ours is ready only when its own process tree listens on the ports, and the
whole tree ends with the run — on Ctrl-C, SIGTERM or an error (a spawned native viewer stays open for the user). An
interrupted ``--rerun-save`` leaves no file. A frame with nothing in it (no points in range, no RoIs) is logged as it
is.

The model: ``--checkpoint`` (``.safetensors``), ``--preset`` (untrained weights, with a warning), or by default the demo
model shipped in ``assets/models/`` — until that exists, the ``pop_rcnn_v_lite`` preset with untrained weights and a
visible warning.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes.util
import os
import socket
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from detector.cli import ArgumentParser, UsageError, add_openpcdet_arguments, check_device, check_output_file, parse
from detector.data.fov import model_points
from detector.data.io import read_calib, read_label, read_points
from detector.data.kitti import KittiDataset, find_frame_files, labels_to_lidar, unique_ids
from workbench.analysis.matching import MATCH_IOU
from workbench.process import (
    ChildServer,
    exposure_warning,
    find_rerun,
    free_port,
    http_get,
    parse_host,
    resolve_port,
    run_cli,
    url_host,
)

__all__ = [
    "DEMO_CHECKPOINT",
    "DEMO_MODELS",
    "FrameInput",
    "frame_labels",
    "load_demo_model",
    "main",
    "resolve_frames",
    "resolve_model",
]

REPO = Path(__file__).resolve().parents[1]
DEFAULT_PRESET = "pop_rcnn_v_lite"
DEMO_MODELS = {name: REPO / "assets" / "models" / f"{name}.safetensors" for name in (DEFAULT_PRESET, "voxel_rcnn_lite")}
"""The demo models trained by this project (``assets/models/README.md`` is their model card)."""
DEMO_CHECKPOINT = DEMO_MODELS[DEFAULT_PRESET]
POINT_SUFFIXES = (".bin", ".npy", ".pcd", ".ply")


@dataclass(frozen=True)
class FrameInput:
    """One frame to inspect: its point file and, when known, label and calibration files."""

    points: Path
    label: Path | None
    calib: Path | None
    name: str


def resolve_frames(
    target: str | os.PathLike[str],
    *,
    labels: str | None = None,
    calib: str | None = None,
    split: str = "val",
    ids: Sequence[str] | None = None,
) -> list[FrameInput]:
    """The frames a FRAME argument stands for: a point file, a folder of them, or a KITTI root (module docstring)."""
    p = Path(target)
    if not p.exists():
        raise UsageError(f"{p}: no such file or directory")
    if p.is_file():
        found = find_frame_files(p)
        label = Path(labels) if labels else found.label
        cal = Path(calib) if calib else found.calib
        if label is not None and cal is None:
            raise UsageError(f"{label}: labels need a calibration file (--calib) to become LiDAR boxes")
        return [FrameInput(p, label, cal, found.frame_id)]
    if labels or calib:
        raise UsageError("--labels/--calib apply to a single frame; a dataset folder brings its own")
    if (p / "training" / "velodyne").is_dir() or (p / "testing" / "velodyne").is_dir():
        part = "training" if (p / "training" / "velodyne").is_dir() else "testing"
        ds = KittiDataset(p, split=split, part=part)
        chosen = unique_ids(ids, "--ids") if ids else ds.ids
        out = []
        for fid in chosen:
            f = ds.files(fid)
            out.append(FrameInput(f.points, f.label, f.calib, fid))
        if not out:
            raise UsageError(f"{p}: split {split!r} has no frames")
        return out
    files = sorted(f for f in p.iterdir() if f.is_file() and f.name.lower().endswith(POINT_SUFFIXES))
    if ids:
        ids = unique_ids(ids, "--ids")
        files = [f for f in files if f.name.split(".")[0] in set(ids)]
    if not files:
        raise UsageError(f"{p}: no point files ({', '.join(POINT_SUFFIXES)}) in this folder")
    out = []
    for f in files:
        found = find_frame_files(f)
        out.append(FrameInput(f, found.label, found.calib, found.frame_id))
    return out


def resolve_model(
    checkpoint: str | None,
    preset_name: str | None,
    device: str,
    openpcdet_cfg: str | None = None,
    cfg_root: str | None = None,
):
    """The model to run, and a warning text when its weights are untrained (None otherwise).

    ``checkpoint`` alone: the checkpoint's own config; with ``preset_name`` too: that preset's architecture, which the
    weights must fit exactly. An OpenPCDet checkpoint (``.pth``, or any file with ``openpcdet_cfg``) is converted with
    its model yaml (:mod:`detector.interop.openpcdet`).
    """
    from detector.checkpoint import OPENPCDET_SUFFIXES, load_checkpoint, load_model, read_checkpoint_config
    from detector.config import ConfigError, preset
    from detector.interop.openpcdet import load_openpcdet

    if (openpcdet_cfg or cfg_root) and not checkpoint:
        raise UsageError("--openpcdet-cfg/--cfg-root need an OpenPCDet --checkpoint (.pth)")
    if checkpoint and (checkpoint.lower().endswith(OPENPCDET_SUFFIXES) or openpcdet_cfg):
        if preset_name:
            raise UsageError("--preset cannot be combined with an OpenPCDet checkpoint: its yaml is the architecture")
        model, _ = load_openpcdet(checkpoint, openpcdet_cfg, cfg_root=cfg_root, device=device)
        return model, None
    if cfg_root:
        raise UsageError("--cfg-root is for an OpenPCDet checkpoint (.pth) and its yaml")
    if checkpoint:
        if preset_name:  # load the weights into that preset's architecture: a mismatch names the first bad tensor
            try:
                cfg = preset(preset_name)
            except ConfigError as e:
                raise UsageError(str(e)) from None
            return load_checkpoint(checkpoint, config=cfg, device=device), None
        read_checkpoint_config(checkpoint)
        return load_checkpoint(checkpoint, device=device), None
    if preset_name:
        try:
            model = load_model(preset_name, device=device)
        except ConfigError as e:
            raise UsageError(str(e)) from None
        return model, f"preset {preset_name!r} with UNTRAINED weights: detections are meaningless"
    if DEMO_CHECKPOINT.is_file():
        return load_checkpoint(DEMO_CHECKPOINT, device=device), None
    model = load_model(DEFAULT_PRESET, device=device)
    return model, (
        f"no demo model at {_shown(DEMO_CHECKPOINT)} yet: using preset {DEFAULT_PRESET!r} with UNTRAINED "
        "weights (the stages are real, the detections are not)"
    )


def _shown(path: Path) -> Path:
    """``path`` relative to the repository when it lies inside it (for messages)."""
    return path.relative_to(REPO) if path.is_relative_to(REPO) else path


def load_demo_model(name: str = DEFAULT_PRESET, *, device: str = "cpu"):
    """The shipped demo model ``name`` (a key of :data:`DEMO_MODELS`), in eval mode.

    Until ``assets/models/<name>.safetensors`` exists, the preset of that name with untrained weights and a
    ``UserWarning`` saying so (every stage still runs; the detections mean nothing).
    """
    import warnings

    from detector.checkpoint import load_checkpoint, load_model

    if name not in DEMO_MODELS:
        raise ValueError(f"no demo model {name!r}; choose one of {', '.join(DEMO_MODELS)}")
    path = DEMO_MODELS[name]
    if path.is_file():
        model = load_checkpoint(path, device=device)
    else:
        warnings.warn(f"no demo model at {_shown(path)} yet: preset {name!r} with UNTRAINED weights", stacklevel=2)
        model = load_model(name, device=device)
    return model.eval()


def frame_labels(frame: FrameInput, dets, class_names: Sequence[str]):
    """Ground truth of a frame with the TP/FP/FN status of its detections (per class, 3D IoU 0.7/0.5/0.5)."""
    from workbench.analysis.matching import match_frame
    from workbench.rerun_log import FrameLabels

    if frame.label is None or frame.calib is None:
        return None
    gt = labels_to_lidar(read_label(frame.label), read_calib(frame.calib), where=str(frame.label))
    names = np.array(gt.names, dtype=object)
    pred_boxes = dets.boxes.cpu().numpy()
    pred_scores = dets.scores.cpu().numpy()
    pred_names = np.array([class_names[int(k) - 1] for k in dets.labels.cpu().numpy()], dtype=object)
    pred_status = np.full(len(pred_boxes), -1, np.int64)
    gt_status = np.full(len(gt.boxes), -2, np.int64)
    for cls in class_names:
        gi = np.nonzero(names == cls)[0]
        pi = np.nonzero(pred_names == cls)[0]
        m = match_frame(gt.boxes[gi], pred_boxes[pi], pred_scores[pi], MATCH_IOU.get(cls, 0.5), kind="3d")
        pred_status[pi] = np.where(m.pred_gt >= 0, gi[np.maximum(m.pred_gt, 0)] if gi.size else -1, -1)
        gt_status[gi] = np.where(m.gt_pred >= 0, pi[np.maximum(m.gt_pred, 0)] if pi.size else -1, -1)
    return FrameLabels(gt.boxes, gt.names, pred_status, gt_status)


def vulkan_available() -> bool:
    """Whether a Vulkan loader is installed (Rerun's headless renderer needs one, plus Mesa's lavapipe driver)."""
    return ctypes.util.find_library("vulkan") is not None


def rerun_executable() -> str:
    """The Rerun viewer binary (:func:`workbench.process.find_rerun`), or a one-line UsageError."""
    exe = find_rerun()
    if exe is None:
        raise UsageError(
            f"the Rerun viewer ('rerun', from rerun-sdk) was found neither beside {sys.executable} nor on PATH"
        )
    return exe


@contextlib.contextmanager
def _quiet_child_output() -> Iterator[None]:
    """Point fds 1 and 2 at /dev/null while the Rerun client talks to a viewer, so its log lines stay out of ours."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


def _viewer_env() -> dict[str, str]:
    return {"RERUN_ANALYTICS": "0", "RERUN_APP_ONLY": "true"}


def screenshot(rrd: Path, png: Path, size: tuple[int, int] = (1600, 900), settle_s: float = 3.0) -> None:
    """Render a saved recording (with its blueprint) to a PNG with Rerun's headless viewer.

    The viewer runs offscreen (``rerun --headless`` on 127.0.0.1 and a free port, Vulkan through Mesa's lavapipe on a
    machine without a GPU) as a child process whose whole tree ends with this call, opens the recording, is given
    ``settle_s`` seconds to load and lay it out, and saves a screenshot.
    """
    import rerun.experimental as rrx

    exe = rerun_executable()
    if not vulkan_available():
        raise UsageError("--screenshot needs a Vulkan driver: install libvulkan1 and mesa-vulkan-drivers")
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_name(f".{png.stem}.partial.png")
    port = free_port()
    cmd = [exe, "--headless", "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen"]
    cmd += ["--window-size", f"{size[0]}x{size[1]}"]
    try:
        with ChildServer(
            cmd, name="headless Rerun viewer", host="127.0.0.1", ports={"--port": port}, env=_viewer_env()
        ) as srv:
            srv.wait_ready(timeout=READY_TIMEOUT_S, probe=lambda: http_get("127.0.0.1", port) is not None)
            try:
                with _quiet_child_output():
                    client = rrx.ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                    client.open(str(rrd.resolve()))
                    time.sleep(settle_s)
                    client.save_screenshot(str(tmp))
            except (RuntimeError, OSError, TimeoutError) as e:
                first = (str(e).splitlines() or [type(e).__name__])[0][:200]
                raise UsageError(f"headless Rerun viewer failed to take the screenshot ({first})") from None
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise UsageError("headless Rerun viewer wrote no screenshot")
        try:
            _publish(tmp, png)
        except OSError as e:  # named by the user's path, not the hidden temporary file
            raise UsageError(f"{png}: writing the screenshot failed ({e.strerror or e})") from None
    finally:
        if tmp.exists():
            tmp.unlink()


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    p = ArgumentParser(
        prog="python -m workbench.inspect",
        description="Run POP-RCNN on a frame and log every stage to Rerun.",
        epilog="Example: python -m workbench.inspect assets/kitti_sim/training/velodyne/000000.bin "
        "--rerun-save out.rrd",
    )
    p.add_argument("frame", help="point file, folder of point files, or KITTI dataset root")
    p.add_argument("--labels", help="KITTI label_2 file (default: found next to a KITTI-layout frame)")
    p.add_argument("--calib", help="KITTI calib file (default: found next to a KITTI-layout frame)")
    p.add_argument(
        "--split", default="val", help="ImageSets split of a dataset root (default val; 'all' = every frame)"
    )
    p.add_argument("--ids", nargs="+", help="frame ids of a dataset root or folder")
    p.add_argument("--max-frames", type=int, default=None, help="inspect at most this many frames (1 or more)")
    p.add_argument(
        "--checkpoint",
        help="a .safetensors checkpoint, or an OpenPCDet .pth with --openpcdet-cfg (default: the demo model)",
    )
    p.add_argument("--preset", help="a preset: untrained weights, or with --checkpoint the architecture to load into")
    add_openpcdet_arguments(p)
    out = p.add_mutually_exclusive_group()
    out.add_argument("--rerun-save", metavar="OUT.rrd", help="write a recording (default: <frame>.rrd here)")
    out.add_argument("--rerun-spawn", action="store_true", help="stream to a native viewer started on a free port")
    out.add_argument("--rerun-connect", metavar="URL", help="stream to a running viewer (rerun+http://HOST:PORT/proxy)")
    out.add_argument(
        "--rerun-serve", action="store_true", help="serve a web viewer (127.0.0.1, free port) until Ctrl-C"
    )
    p.add_argument("--host", default="127.0.0.1", help="address --rerun-serve binds, IPv4 or IPv6 (default 127.0.0.1)")
    p.add_argument("--port", default="auto", help="gRPC port for --rerun-serve/--rerun-spawn ('auto' = a free one)")
    p.add_argument("--web-port", default="auto", help="web viewer port for --rerun-serve ('auto' = a free one)")
    p.add_argument("--screenshot", metavar="OUT.png", help="render the recording to a PNG with the headless viewer")
    p.add_argument("--score-thresh", type=float, default=0.0, help="hide detections below this score")
    p.add_argument(
        "--rois",
        default="top-5",
        help="RoIs whose grid pyramid is shown: all, top-K, or RoI rows like 3,17 (below the model's RoIs per frame)",
    )
    p.add_argument("--color-points-by", choices=("intensity", "height"), default="intensity")
    p.add_argument("--color-sparse-by", choices=("pca", "norm"), default="pca")
    p.add_argument("--color-grid-by", choices=("norm", "level"), default="norm", help="POP-Pool grid point colours")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    return p


READY_TIMEOUT_S = 120.0
"""How long a started Rerun server or viewer gets to listen and answer (generous: a loaded machine is slow)."""
FLUSH_TIMEOUT_S = 120.0
"""How long the logged data gets to reach a viewer over gRPC before the run fails."""
RERUN_URL_SCHEMES = ("rerun", "rerun+http", "rerun+https")


def _publish(tmp: Path, path: Path) -> None:
    """Give a finished temporary file the usual permissions (0o666 less the umask; mkstemp makes it 0600) and rename
    it to ``path``."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def check_rerun_url(url: str, timeout: float = 5.0) -> str:
    """``--rerun-connect URL`` before any work: the URL's form, and something at HOST:PORT answering like Rerun's gRPC
    server (which answers plain HTTP too). One-line UsageError for a malformed URL or a dead or foreign endpoint."""
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    try:
        port = parts.port
    except ValueError:
        port = -1
    if parts.scheme not in RERUN_URL_SCHEMES or not parts.hostname or parts.path != "/proxy" or port == -1:
        raise UsageError(f"--rerun-connect {url!r}: expected rerun+http://HOST:PORT/proxy")
    host, port = parts.hostname, port or 9876
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as e:
        refused = isinstance(e, ConnectionRefusedError)
        why = "nothing listens there" if refused else (e.strerror or str(e) or "timed out")
        raise UsageError(f"--rerun-connect {url}: cannot reach {host}:{port} ({why}); is the viewer running?") from None
    if parts.scheme == "rerun+http" and http_get(host, port, "/", timeout=timeout) is None:
        raise UsageError(f"--rerun-connect {url}: {host}:{port} does not answer like a Rerun viewer")
    return url


def _rois_arg(value: str) -> str | list[int]:
    if value == "all":
        return value
    if value.startswith("top-"):
        if not value[4:].isdigit() or int(value[4:]) < 1:
            raise UsageError(f"--rois top-K needs a number of at least 1, got {value!r}")
        return value
    try:
        ids = [int(v) for v in value.split(",")]
    except ValueError:
        raise UsageError(f"--rois must be all, top-K or comma-separated ids, got {value!r}") from None
    if min(ids) < 0:
        raise UsageError(f"--rois ids are RoI rows, 0 or more, got {value!r}")
    return ids


def _check_args(args: argparse.Namespace) -> None:
    """Every check that needs neither the frames nor the model: made before any work."""
    check_device(args.device)
    if args.max_frames is not None and args.max_frames < 1:
        raise UsageError(f"--max-frames must be at least 1, got {args.max_frames}")
    saving = not (args.rerun_spawn or args.rerun_connect or args.rerun_serve)
    if args.screenshot:
        if not saving:
            raise UsageError("--screenshot renders a saved recording: combine it with --rerun-save (or no output flag)")
        check_output_file(Path(args.screenshot), "--screenshot", create_parents=True)
        rerun_executable()
        if not vulkan_available():
            raise UsageError("--screenshot needs a Vulkan driver: install libvulkan1 and mesa-vulkan-drivers")
    if args.rerun_save:
        check_output_file(Path(args.rerun_save), "--rerun-save")
    if args.rerun_serve:
        args.host = parse_host(args.host)
        for flag in ("--port", "--web-port"):
            value = getattr(args, flag[2:].replace("-", "_"))
            if value != "auto":
                resolve_port(value, flag, args.host)
        if args.port != "auto" and args.port == args.web_port:
            raise UsageError(f"--port and --web-port must differ, both are {args.port}")
        rerun_executable()
    elif args.rerun_spawn:
        if args.port != "auto":
            resolve_port(args.port, "--port", "127.0.0.1")
        rerun_executable()
    elif args.rerun_connect:
        check_rerun_url(args.rerun_connect)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    parser = build_parser()
    args = parse(parser, argv)
    return run_cli(parser.prog, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    import rerun as rr
    from tqdm.auto import tqdm

    from workbench.rerun_log import default_blueprint, log_static, log_trace

    _check_args(args)
    rois = _rois_arg(args.rois)
    frames = resolve_frames(args.frame, labels=args.labels, calib=args.calib, split=args.split, ids=args.ids)
    if args.max_frames is not None:
        frames = frames[: args.max_frames]
    for fr in frames:  # validate every input before anything is written
        cloud = read_points(fr.points)
        if fr.label is not None:
            read_label(fr.label)
        if fr.calib is not None:
            read_calib(fr.calib)
        del cloud
    save_path: Path | None = None
    if not (args.rerun_spawn or args.rerun_connect or args.rerun_serve):
        save_path = check_output_file(
            Path(args.rerun_save) if args.rerun_save else Path.cwd() / f"{frames[0].name}.rrd", "--rerun-save"
        )
    model, warning = resolve_model(args.checkpoint, args.preset, args.device, args.openpcdet_cfg, args.cfg_root)
    if warning:
        print(f"WARNING: {warning}", file=sys.stderr)
    class_names = model.cfg.class_names
    max_rois = int(model.cfg.rpn.nms_test.post_max)
    if isinstance(rois, list) and max(rois) >= max_rois:
        raise UsageError(
            f"--rois {args.rois}: no such RoI; this model keeps at most {max_rois} RoIs per frame "
            f"(ids 0-{max_rois - 1})"
        )

    rec = rr.RecordingStream("pop_rcnn_workbench", recording_id=f"inspect-{frames[0].name}-{int(time.time())}")
    blueprint = default_blueprint()
    with contextlib.ExitStack() as stack:
        tmp_rrd: Path | None = None
        server: ChildServer | None = None
        url = ""
        if save_path is not None:
            fd, name = tempfile.mkstemp(prefix=f".{save_path.name}.", suffix=".partial", dir=save_path.parent)
            os.close(fd)
            tmp_rrd = Path(name)
            stack.callback(lambda: tmp_rrd.unlink(missing_ok=True))  # gone already after a successful rename
            rec.save(str(tmp_rrd), default_blueprint=blueprint)
        elif args.rerun_connect:
            url = args.rerun_connect
            rec.connect_grpc(url, default_blueprint=blueprint)
        elif args.rerun_spawn:
            stack.enter_context(_spawn_viewer(args, rec, blueprint))
            url = "the spawned viewer"
        else:
            server, url = _serve(args, rec, blueprint, stack)
        if save_path is None:
            stack.callback(rec.disconnect)  # before the server goes (the exit stack runs backwards)
        log_static(rec, class_names)
        bar = tqdm(frames, desc="inspect", unit="frame", disable=len(frames) < 2)
        for i, fr in enumerate(bar):
            cloud = read_points(fr.points)
            calib = read_calib(fr.calib) if fr.calib is not None else None
            points, note = model_points(cloud.points, calib, fr.points, model.cfg.data)
            if note:
                print(f"note: {note}", file=sys.stderr)
            out = model.detect(points, trace=True)
            assert out.trace is not None
            labels = frame_labels(fr, out.detections, class_names)
            frame_rois = rois
            if isinstance(rois, list):
                n_rois = int(out.trace.grid.rois.shape[0])
                frame_rois = [r for r in rois if r < n_rois]
                if len(frame_rois) < len(rois):
                    skipped = ",".join(str(r) for r in rois if r >= n_rois)
                    print(f"note: {fr.name}: RoI {skipped} not shown: this frame has {n_rois} RoIs", file=sys.stderr)
            log_trace(
                rec,
                out.trace,
                class_names,
                frame=i,
                labels=labels,
                rois=frame_rois,
                color_points_by=args.color_points_by,
                color_sparse_by=args.color_sparse_by,
                color_grid_by=args.color_grid_by,
                score_thresh=args.score_thresh,
                title=f"{fr.name} — {model.cfg.name}",
            )
            total = sum(out.trace.timings.values())
            msg = f"{fr.name}: {len(cloud):,} points"
            if len(points) != len(cloud):
                msg += f" ({len(points):,} in the camera field of view)"
            msg += f", {len(out.detections)} detections, {total:.2f} s"
            if labels is not None and labels.pred_status is not None:
                msg += f", TP {int((labels.pred_status >= 0).sum())} / FP {int((labels.pred_status < 0).sum())}"
                msg += f" / FN {int((labels.gt_status == -1).sum())}"
            tqdm.write(msg) if len(frames) > 1 else print(msg)
        if tmp_rrd is not None and save_path is not None:
            try:
                rec.flush()
                rec.disconnect()
                _publish(tmp_rrd, save_path)
            except (OSError, RuntimeError) as e:  # named by the user's path, not the hidden temporary file
                what = getattr(e, "strerror", None) or (str(e).splitlines() or [type(e).__name__])[0][:200]
                raise UsageError(f"{save_path}: writing the recording failed ({what})") from None
            print(f"wrote {save_path} ({save_path.stat().st_size / 1e6:.1f} MB); view it with: rerun {save_path}")
            if args.screenshot:
                screenshot(save_path, Path(args.screenshot))
                print(f"wrote {args.screenshot}")
            return 0
        try:
            rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except RuntimeError as e:
            first = (str(e).splitlines() or [type(e).__name__])[0][:200]
            raise UsageError(f"streaming to {url} failed ({first})") from None
        if server is None:
            print(f"streamed {len(frames)} frame(s) to {url}")
            return 0
        print(f"serving the web viewer at {url}  (Ctrl-C to stop)", flush=True)
        try:
            status = server.wait()
        except KeyboardInterrupt:  # Ctrl-C, or SIGTERM (Terminated): the normal end of serving
            print("stopping the viewer server", file=sys.stderr, flush=True)
            return 0
        print(f"{PROG}: error: the Rerun server exited by itself (status {status})", file=sys.stderr)
        return 1
    return 0


PROG = "python -m workbench.inspect"


def _serve(args: argparse.Namespace, rec, blueprint, stack: contextlib.ExitStack) -> tuple[ChildServer, str]:
    """Start ``rerun --serve-web`` bound to ``--host`` on free (or given) ports, check that it is ours and answers, and
    connect the recording to it. The server's whole process tree ends when ``stack`` closes."""
    exe = rerun_executable()
    host = args.host
    grpc_port = resolve_port(args.port, "--port", host)
    web_port = resolve_port(args.web_port, "--web-port", host)
    while web_port == grpc_port:  # two 'auto' ports picked the same number
        web_port = resolve_port(args.web_port, "--web-port", host)
    warning = exposure_warning(host)
    if warning:
        print(warning, file=sys.stderr)
    cmd = [exe, "--serve-web", "--bind", host, "--port", str(grpc_port), "--web-viewer-port", str(web_port)]
    server = stack.enter_context(
        ChildServer(
            cmd,
            name="rerun --serve-web",
            host=host,
            ports={"--port": grpc_port, "--web-port": web_port},
            env={"RERUN_ANALYTICS": "0"},
        )
    )
    probe_host = url_host(host).strip("[]")

    def answers() -> bool:
        page = http_get(probe_host, web_port, "/")
        return page is not None and page[0] == 200 and b"rerun" in page[1].lower()

    server.wait_ready(timeout=READY_TIMEOUT_S, probe=answers)
    show = url_host(host)
    grpc_url = f"rerun+http://{show}:{grpc_port}/proxy"
    rec.connect_grpc(grpc_url, default_blueprint=blueprint)
    if warning:
        print(f"bound to {host} on ports {grpc_port} (gRPC) and {web_port} (web viewer)", file=sys.stderr)
    return server, f"http://{show}:{web_port}/?url={grpc_url}"


@contextlib.contextmanager
def _spawn_viewer(args: argparse.Namespace, rec, blueprint) -> Iterator[None]:
    """A native Rerun viewer on 127.0.0.1 and a free (or the given) port, streamed to; it stays open after this run
    once it is up (it is the user's window), and is ended if it never comes up."""
    exe = rerun_executable()
    port = resolve_port(args.port, "--port", "127.0.0.1")
    cmd = [exe, "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen", "--memory-limit", "75%"]
    with ChildServer(
        cmd, name="the Rerun viewer", host="127.0.0.1", ports={"--port": port}, env=_viewer_env(), detach=True
    ) as viewer:
        viewer.wait_ready(timeout=READY_TIMEOUT_S, probe=lambda: http_get("127.0.0.1", port) is not None)
        viewer.release()
        rec.connect_grpc(f"rerun+http://127.0.0.1:{port}/proxy", default_blueprint=blueprint)
        yield


if __name__ == "__main__":
    raise SystemExit(main())
