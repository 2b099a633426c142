"""Training: data pipeline, augmentation, GT database, the loop, SWA and precise BN (``python -m detector.train``).

Targets and losses live beside the heads that own them (:mod:`detector.rpn_targets`, :mod:`detector.roi_targets`);
nothing outside this package imports it, and it never imports the workbench (validation comes in as a callable).
"""
