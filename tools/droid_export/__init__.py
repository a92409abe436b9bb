"""pvfusion's DROID-SLAM exporter.

Used together with an *unmodified* DROID-SLAM checkout: :func:`hooks.install` wraps, at run
time, the global bundle adjustment that ``Droid.terminate()`` runs (``FactorGraph.update_lowmem``
and, inside it, the update operator and ``DepthVideo.ba``), captures what the last BA step was
given, and :func:`writer.write_frontend` writes it as ``frontend.safetensors`` (contract v1,
``docs/formats.md``). No DROID code is part of this package; it only names DROID's attributes,
all of them in :mod:`droid_export.hooks` (``DROID_API``).

The capture and write path works on NumPy arrays as well as on torch tensors, so it is tested
without a GPU, without DROID and without torch (``tools/droid_export/tests``).
"""

from .arrays import to_numpy
from .hooks import Capture, DroidHooks, DroidVersionError, install
from .timestamps import StampError, read_cam0_stamps, stream_to_stamps
from .writer import ExportError, build_tensors, write_frontend, write_npz

__all__ = [
    "Capture",
    "DroidHooks",
    "DroidVersionError",
    "ExportError",
    "StampError",
    "build_tensors",
    "install",
    "read_cam0_stamps",
    "stream_to_stamps",
    "to_numpy",
    "write_frontend",
    "write_npz",
]

__version__ = "1"
