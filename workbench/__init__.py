"""The POP-RCNN workbench: every stage of the detector logged to Rerun or served with viser, plus the analyses."""

from detector.startup import guard_tool_start

guard_tool_start()  # a tool's process: Ctrl-C / SIGTERM during its imports is one line, not a traceback
