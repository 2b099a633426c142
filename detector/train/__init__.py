"""Training: targets, losses, augmentation, the data pipeline and the loop (``python -m detector.train``)."""
