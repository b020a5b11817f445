"""mcubed: marker-free model reconstruction and motion tracking from 3D voxel data."""

from .api import make_report, run
from .errors import InputError, McubedError
from .volumes import Grid, VolumeSequence, open_volumes, save_volumes

__version__ = "0.1.0"

__all__ = [
    "Grid",
    "InputError",
    "McubedError",
    "make_report",
    "run",
    "VolumeSequence",
    "open_volumes",
    "save_volumes",
    "__version__",
]
