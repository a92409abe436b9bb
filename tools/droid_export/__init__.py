"""pvfusion's DROID-SLAM exporter.

Used together with an *unmodified* DROID-SLAM checkout: :func:`hooks.install` wraps, at run
time, the global bundle adjustment that ``Droid.terminate()`` runs (``FactorGraph.update_lowmem``
and, inside it, the update operator and ``DepthVideo.ba``), captures what the last BA step was
given, and :func:`writer.write_frontend` writes it as ``frontend.safetensors`` (contract v1,
``docs/formats.md``). No DROID code is part of this package; it only names DROID's attributes,
all of them in :mod:`droid_export.hooks` (``DROID_API``).

:func:`capture_file.save_capture` dumps the raw capture (``droid_capture.npz``) before it is
validated, and :func:`capture_file.load_capture` reads it back, so that a refused export can be
redone without DROID (``run_euroc.py --from-capture``).

The capture and write path works on NumPy arrays as well as on torch tensors, so it is tested
without a GPU, without DROID and without torch (``tools/droid_export/tests``).
"""

from .arrays import to_numpy
from .capture_file import CaptureFileError, load_capture, save_capture
from .hooks import Capture, DroidHooks, DroidVersionError, UpmaskStore, install
from .timestamps import StampError, read_cam0_stamps, stream_to_stamps
from .writer import ExportError, build_tensors, write_frontend, write_npz

__all__ = [
    "Capture",
    "CaptureFileError",
    "DroidHooks",
    "DroidVersionError",
    "ExportError",
    "StampError",
    "UpmaskStore",
    "build_tensors",
    "install",
    "load_capture",
    "read_cam0_stamps",
    "save_capture",
    "stream_to_stamps",
    "to_numpy",
    "write_frontend",
    "write_npz",
]

__version__ = "1"
