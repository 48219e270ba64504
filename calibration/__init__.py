"""Camera calibration for cathtrack: cameras, rig files, and the calibration workflow."""

import pipeline  # noqa: F401  (sets numba's cache folder before camera imports numba)
from calibration.camera import Camera
from calibration.rig import Rig

__all__ = ["Camera", "Rig"]
