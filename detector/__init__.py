"""POP-RCNN in pure PyTorch: box geometry, frame I/O, the simulator, and the detector.

Paper: ``../shared/paper/pop-rcnn.tex``. Importing ``detector`` needs only torch and numpy.

    >>> import detector
    >>> model = detector.load_model("pop_rcnn_v_lite")          # a preset (untrained) or a .safetensors checkpoint
    >>> out = model.detect(points, trace=True)                   # points: (N, >=4) array
    >>> out.detections.boxes, out.trace.grid.levels[0].points
"""

from detector.config import DetectorConfig, preset
from detector.model import PopRcnn, load_model

__all__ = ["DetectorConfig", "PopRcnn", "load_model", "preset"]
__version__ = "0.1.0"
