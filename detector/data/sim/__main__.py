"""``python -m detector.data.sim``: see :mod:`detector.data.sim.cli`."""

from detector.data.sim.cli import main

raise SystemExit(main())
