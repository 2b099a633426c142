"""POP-RCNN in pure PyTorch: box geometry, frame I/O, the simulator, and (as it lands) the detector itself.

Paper: ``../shared/paper/pop-rcnn.tex``. Importing ``detector`` needs only torch and numpy.
"""

__version__ = "0.1.0"
