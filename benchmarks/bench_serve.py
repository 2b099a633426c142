"""Browser viewing cost: time from starting the viser app to the first rendered frame in headless Chromium, and the
size of the scene sent to the browser, for a ~120k-point frame.

Measured in one run: the detector's forward with trace (reported apart), building the app (server + every layer),
loading the page in Debian's Chromium (Playwright, ``executable_path=/usr/bin/chromium``, software WebGL) until the
canvas shows a drawn frame (a screenshot with > 1 % non-background pixels), and the serialized scene size. Goal here:
<= 10 s from start to the first rendered frame.

Run: ``python benchmarks/bench_serve.py [--frame FILE] [--preset pop_rcnn_v_lite]``.
"""

from __future__ import annotations

import argparse
import io
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from detector.checkpoint import load_model
from workbench.session import model_input
from workbench.viser_app import CHROMIUM, CHROMIUM_ARGS, ViewFrame, WorkbenchApp, start_server

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "kitti" / "training" / "velodyne" / "000001.bin"
ASSET = REPO / "assets" / "kitti_sim" / "training" / "velodyne" / "000000.bin"


def drawn_fraction(png: bytes) -> float:
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    background = np.median(img.reshape(-1, 3), axis=0)
    return float((np.abs(img - background).sum(axis=2) > 30).mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frame", type=Path, default=REAL if REAL.is_file() else ASSET)
    parser.add_argument("--preset", default="pop_rcnn_v_lite")
    parser.add_argument("--timeout", type=float, default=120.0)
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright  # optional dev dependency (a browser driver)

    torch.manual_seed(0)
    model = load_model(args.preset)
    points = model_input(model, args.frame)  # what the model sees: its camera-FOV crop applied
    t = time.perf_counter()
    trace = model.detect(points, trace=True).trace
    t_model = time.perf_counter() - t

    t0 = time.perf_counter()
    app = WorkbenchApp(
        start_server(),
        [ViewFrame(args.frame.stem, trace)].__getitem__,
        1,
        model.cfg.class_names,
        max_points=len(points),
    )
    t_app = time.perf_counter() - t0
    size = len(app.server.get_scene_serializer().serialize())
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=list(CHROMIUM_ARGS), headless=True)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(app.url)
            page.wait_for_selector("canvas", timeout=args.timeout * 1000)
            t_connect = time.perf_counter() - t0
            frac = 0.0
            while time.perf_counter() - t0 < args.timeout:
                frac = drawn_fraction(page.screenshot())
                if frac > 0.01:
                    break
                time.sleep(0.2)
            t_first = time.perf_counter() - t0
            browser.close()
    finally:
        app.stop()
    print(f"frame {args.frame} ({len(points):,} points), model {args.preset}")
    print(f"detector forward with trace (not counted)   {t_model:7.2f} s")
    print(f"app built (server + all layers)              {t_app:7.2f} s")
    print(f"page loaded, canvas present                  {t_connect:7.2f} s")
    print(f"first rendered frame ({100 * frac:.1f} % pixels drawn)    {t_first:7.2f} s (goal <= 10 s)")
    print(f"scene transfer size (serialized, zstd)       {size / 1e6:7.2f} MB")


if __name__ == "__main__":
    main()
