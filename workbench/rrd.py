"""Reading a saved ``.rrd`` back: which entity paths it holds and how many instances each logged.

Kept in one place because Rerun's reader API moves between releases (``rerun.dataframe`` is gone in 0.41; the chunk
reader is ``rerun.chunk.RrdReader``, VISUALIZATION.md §3.1).
"""

from __future__ import annotations

import os
from collections import defaultdict

__all__ = ["entity_instance_counts"]

_COUNT_COMPONENTS = (
    "Points3D:positions",
    "Boxes3D:centers",
    "Boxes3D:half_sizes",
    "TextDocument:text",
    "Image:buffer",
    "Scalars:scalars",
)


def entity_instance_counts(path: str | os.PathLike[str]) -> dict[str, int]:
    """Instances per entity path (leading ``/`` dropped), summed over all rows of the recording.

    Points and boxes count their positions/centres, images and text documents count 1 per row.
    """
    from rerun.chunk import RrdReader

    counts: dict[str, int] = defaultdict(int)
    for chunk in RrdReader(str(path)).stream().to_chunks():
        entity = str(chunk.entity_path).lstrip("/")
        if entity.startswith("__"):
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        comp = next((c for c in _COUNT_COMPONENTS if c in names), None)
        if comp is None:
            counts.setdefault(entity, 0)
            continue
        col = rb.column(comp)
        for i in range(len(col)):
            cell = col[i]
            if comp in ("TextDocument:text", "Image:buffer", "Scalars:scalars"):
                counts[entity] += 1
            else:
                counts[entity] += len(cell.values) if cell.is_valid else 0
    return dict(counts)
