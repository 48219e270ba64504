"""cathtrack: shape and tip tracking of magnetically steered catheters.

Stages (one module each): segmentation, carving, filtering, ultrasound, fitting, kinematics,
prbm, compliance, observers; `run` composes them, `cli` is the command line.
"""

from pipeline._numba_cache import configure as _configure_numba_cache

_configure_numba_cache()  # before any kernel module imports numba (see there)

__version__ = "0.1.0"
