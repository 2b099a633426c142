"""POP-RCNN in pure PyTorch: box geometry, frame I/O, the simulator, and the detector.

Paper: ``../shared/paper/pop-rcnn.tex``. Importing ``detector`` needs only torch and numpy; the model is imported on
first use, so ``import detector.boxes`` stays light.

    >>> import detector
    >>> model = detector.load_model("pop_rcnn_v_lite")          # a preset (untrained) or a .safetensors checkpoint
    >>> out = model.detect(points, trace=True)                   # points: (N, >=4) array
    >>> out.detections.boxes, out.trace.grid.levels[0].points
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from detector.startup import guard_tool_start

guard_tool_start()  # a tool's process: Ctrl-C / SIGTERM during its imports is one line, not a traceback

if TYPE_CHECKING:
    from detector.checkpoint import load_model
    from detector.config import DetectorConfig, preset
    from detector.model import PopRcnn

__all__ = ["DetectorConfig", "PopRcnn", "load_model", "preset"]
__version__ = "0.1.0"

_LAZY = {
    "DetectorConfig": "detector.config",
    "preset": "detector.config",
    "PopRcnn": "detector.model",
    "load_model": "detector.checkpoint",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'detector' has no attribute {name!r}")
