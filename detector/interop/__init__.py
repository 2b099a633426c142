"""Other frameworks' checkpoints as models of this project (``detector.interop.openpcdet``)."""

from detector.interop.openpcdet import (
    OpenPcdetConversion,
    OpenPcdetError,
    config_from_openpcdet,
    convert_openpcdet,
    load_openpcdet,
    read_openpcdet_yaml,
)

__all__ = [
    "OpenPcdetConversion",
    "OpenPcdetError",
    "config_from_openpcdet",
    "convert_openpcdet",
    "load_openpcdet",
    "read_openpcdet_yaml",
]
