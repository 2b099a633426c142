"""The POP-RCNN workbench: every stage of the detector logged to Rerun or served with viser, plus the analyses."""
