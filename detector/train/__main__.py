"""``python -m detector.train`` (see :mod:`detector.train.loop`)."""

from detector.train.loop import main

raise SystemExit(main())
