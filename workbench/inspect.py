"""``python -m workbench.inspect FRAME``: run the detector on a frame and log every stage of it to Rerun.

FRAME is a point file (anything :func:`detector.data.io.read_points` reads), a directory of point files (one step per
frame on the ``frame`` timeline), or a KITTI dataset root (``--split``/``--ids``). Labels and calibration next to a
frame in KITTI layout are found automatically; then ground truth and TP/FP/FN colouring are logged too.

Outputs: ``--rerun-save out.rrd`` (default: ``<frame>.rrd`` in the current folder), ``--rerun-spawn`` (native viewer),
``--rerun-connect URL`` (a running viewer), ``--rerun-serve`` (a web viewer on 127.0.0.1 and a free port unless
``--host``/``--port`` say otherwise). ``--screenshot out.png`` renders the recording with Rerun's headless viewer.

The model: ``--checkpoint`` (``.safetensors``), ``--preset`` (untrained weights, with a warning), or by default the demo
model shipped in ``assets/models/`` — until that exists, the ``pop_rcnn_v_lite`` preset with untrained weights and a
visible warning.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes.util
import ipaddress
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from detector.cli import ArgumentParser, UsageError, add_openpcdet_arguments, parse, run_guarded
from detector.data.fov import model_points
from detector.data.io import read_calib, read_label, read_points
from detector.data.kitti import KittiDataset, find_frame_files, labels_to_lidar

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
MATCH_IOU = {"Car": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
POINT_SUFFIXES = (".bin", ".npy", ".pcd", ".ply")


@dataclass(frozen=True)
class FrameInput:
    """One frame to inspect: its point file and, when known, label and calibration files."""

    points: Path
    label: Path | None
    calib: Path | None
    name: str


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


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
        chosen = list(ids) if ids else ds.ids
        out = []
        for fid in chosen:
            f = ds.files(fid)
            out.append(FrameInput(f.points, f.label, f.calib, fid))
        if not out:
            raise UsageError(f"{p}: split {split!r} has no frames")
        return out
    files = sorted(f for f in p.iterdir() if f.is_file() and f.name.lower().endswith(POINT_SUFFIXES))
    if ids:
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
    from detector.checkpoint import load_checkpoint, read_checkpoint_config
    from detector.config import ConfigError, preset
    from detector.interop.openpcdet import load_openpcdet
    from detector.model import OPENPCDET_SUFFIXES, load_model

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

    from detector.checkpoint import load_checkpoint
    from detector.model import load_model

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
    gt = labels_to_lidar(read_label(frame.label), read_calib(frame.calib))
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


@contextlib.contextmanager
def _quiet_child_output() -> Iterator[None]:
    """Point fds 1 and 2 at /dev/null while a child process starts, so its log lines stay out of our output."""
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


def screenshot(rrd: Path, png: Path, size: tuple[int, int] = (1600, 900), settle_s: float = 3.0) -> None:
    """Render a saved recording (with its blueprint) to a PNG with Rerun's headless viewer.

    The viewer runs offscreen (``rerun --headless``, Vulkan through Mesa's lavapipe on a machine without a GPU), opens
    the recording, is given ``settle_s`` seconds to load and lay it out, and saves a screenshot.
    """
    import rerun.experimental as rrx

    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if exe is None:
        raise UsageError("the 'rerun' command (rerun-sdk) is not installed in this environment")
    if not vulkan_available():
        raise UsageError("--screenshot needs a Vulkan driver: install libvulkan1 and mesa-vulkan-drivers")
    png.parent.mkdir(parents=True, exist_ok=True)
    tmp = png.with_name(f".{png.stem}.partial.png")
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    client = None
    try:
        try:
            with _quiet_child_output():
                client = rrx.ViewerClient.spawn(
                    headless=True, port=free_port(), hide_welcome_screen=True, executable_path=exe
                )
            client.open(str(rrd.resolve()))
            time.sleep(settle_s)
            client.save_screenshot(str(tmp))
        except (RuntimeError, OSError, TimeoutError) as e:
            first = (str(e).splitlines() or [type(e).__name__])[0][:200]
            raise UsageError(f"headless Rerun viewer failed to take the screenshot ({first})") from None
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise UsageError("headless Rerun viewer wrote no screenshot")
        os.replace(tmp, png)
    finally:
        if client is not None:
            try:
                client.quit()
            except Exception:  # the viewer may already be gone; nothing left to clean up
                pass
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
    p.add_argument("--max-frames", type=int, default=None, help="inspect at most this many frames")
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
    p.add_argument("--host", default="127.0.0.1", help="address --rerun-serve binds (default 127.0.0.1)")
    p.add_argument("--port", default="auto", help="gRPC port for --rerun-serve/--rerun-spawn ('auto' = a free one)")
    p.add_argument("--web-port", default="auto", help="web viewer port for --rerun-serve ('auto' = a free one)")
    p.add_argument("--screenshot", metavar="OUT.png", help="render the recording to a PNG with the headless viewer")
    p.add_argument("--score-thresh", type=float, default=0.0, help="hide detections below this score")
    p.add_argument("--rois", default="top-5", help="RoIs whose grid pyramid is shown: all, top-K, or ids like 3,17")
    p.add_argument("--color-points-by", choices=("intensity", "height"), default="intensity")
    p.add_argument("--color-sparse-by", choices=("pca", "norm"), default="pca")
    p.add_argument("--color-grid-by", choices=("norm", "level"), default="norm", help="POP-Pool grid point colours")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    return p


def _port(value: str) -> int:
    if value == "auto":
        return free_port()
    if not value.isdigit() or not 0 < int(value) < 65536:
        raise UsageError(f"port must be 'auto' or 1-65535, got {value!r}")
    return int(value)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    parser = build_parser()
    args = parse(parser, argv)
    return run_guarded(parser.prog, lambda: _run(args))


def _run(args: argparse.Namespace) -> int:
    import rerun as rr
    from tqdm.auto import tqdm

    from workbench.rerun_log import default_blueprint, log_static, log_trace

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError("--device cuda asked for, but no CUDA device is available")
    rois: str | list[int] = args.rois
    if args.rois not in ("all",) and not args.rois.startswith("top-"):
        try:
            rois = [int(v) for v in args.rois.split(",")]
        except ValueError:
            raise UsageError(f"--rois must be all, top-K or comma-separated ids, got {args.rois!r}") from None
    elif args.rois.startswith("top-") and not args.rois[4:].isdigit():
        raise UsageError(f"--rois top-K needs a number, got {args.rois!r}")
    frames = resolve_frames(args.frame, labels=args.labels, calib=args.calib, split=args.split, ids=args.ids)
    if args.max_frames is not None:
        frames = frames[: max(args.max_frames, 0)]
    for fr in frames:  # validate every input before anything is written
        cloud = read_points(fr.points)
        if fr.label is not None:
            read_label(fr.label)
        if fr.calib is not None:
            read_calib(fr.calib)
        del cloud
    model, warning = resolve_model(args.checkpoint, args.preset, args.device, args.openpcdet_cfg, args.cfg_root)
    if warning:
        print(f"WARNING: {warning}", file=sys.stderr)
    class_names = model.cfg.class_names

    save_path: Path | None = None
    if not (args.rerun_spawn or args.rerun_connect or args.rerun_serve):
        save_path = Path(args.rerun_save) if args.rerun_save else Path.cwd() / f"{frames[0].name}.rrd"
        if save_path.is_dir():
            raise UsageError(f"{save_path}: is a directory; give a file name ending in .rrd")
        if not save_path.parent.exists():
            raise UsageError(f"{save_path.parent}: output folder does not exist")
    rec = rr.RecordingStream("pop_rcnn_workbench", recording_id=f"inspect-{frames[0].name}-{int(time.time())}")
    tmp_rrd: Path | None = None
    server: subprocess.Popen | None = None
    blueprint = default_blueprint()
    try:
        if save_path is not None:
            fd, name = tempfile.mkstemp(prefix=f".{save_path.stem}.", suffix=".rrd.partial", dir=save_path.parent)
            os.close(fd)
            tmp_rrd = Path(name)
            rec.save(str(tmp_rrd), default_blueprint=blueprint)
        elif args.rerun_connect:
            rec.connect_grpc(args.rerun_connect, default_blueprint=blueprint)
        elif args.rerun_spawn:
            rec.spawn(port=_port(args.port), default_blueprint=blueprint)
        else:
            server, url = _serve(args, rec, blueprint)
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
            log_trace(
                rec,
                out.trace,
                class_names,
                frame=i,
                labels=labels,
                rois=rois,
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
        rec.flush()
        if tmp_rrd is not None and save_path is not None:
            rec.disconnect()
            os.replace(tmp_rrd, save_path)
            tmp_rrd = None
            print(f"wrote {save_path} ({save_path.stat().st_size / 1e6:.1f} MB); view it with: rerun {save_path}")
            if args.screenshot:
                screenshot(save_path, Path(args.screenshot))
                print(f"wrote {args.screenshot}")
        elif args.screenshot:
            raise UsageError("--screenshot renders a saved recording: combine it with --rerun-save (or no output flag)")
        if server is not None:
            print(f"serving the web viewer at {url}  (Ctrl-C to stop)")
            try:
                server.wait()
            except KeyboardInterrupt:
                print("stopping the viewer server")
    finally:
        if tmp_rrd is not None and tmp_rrd.exists():
            tmp_rrd.unlink()
        if server is not None and server.poll() is None:
            server.terminate()
            server.wait(timeout=10)
    return 0


def _serve(args: argparse.Namespace, rec, blueprint):
    """Start ``rerun --serve-web`` bound to ``--host`` on free (or given) ports and connect the recording to it."""
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if exe is None:
        raise UsageError("the 'rerun' command (rerun-sdk) is not installed in this environment")
    grpc_port, web_port = _port(args.port), _port(args.web_port)
    try:
        unspecified = ipaddress.ip_address(args.host).is_unspecified
    except ValueError:
        raise UsageError(f"--host must be an IP address, got {args.host!r}") from None
    show_host = "127.0.0.1" if unspecified else args.host
    cmd = [exe, "--serve-web", "--bind", args.host, "--port", str(grpc_port), "--web-viewer-port", str(web_port)]
    server = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, "RERUN_ANALYTICS": "0"}
    )
    deadline = time.time() + 20
    while time.time() < deadline:
        if server.poll() is not None:
            err = server.stderr.read().decode(errors="replace").strip().splitlines() if server.stderr else []
            raise UsageError(f"rerun --serve-web exited: {(err or ['no output'])[-1][:200]}")
        try:
            with socket.create_connection((show_host, grpc_port), 0.5):
                break
        except OSError:
            time.sleep(0.2)
    grpc_url = f"rerun+http://{show_host}:{grpc_port}/proxy"
    rec.connect_grpc(grpc_url, default_blueprint=blueprint)
    return server, f"http://{show_host}:{web_port}/?url={grpc_url}"


if __name__ == "__main__":
    raise SystemExit(main())
