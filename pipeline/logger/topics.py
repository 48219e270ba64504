"""Topic names and the keys of the scalar topics, shared by the logger, the layout and replay.

The Foxglove layout (``layout.json``) plots ``/tip.<estimator>_err_mm``,
``/fit/metrics.theta<i>_<axis>_deg`` (joints counted from 0, as ``pipeline.run`` logs them) and
``/timing.<stage>_ms``; building the scalar dictionaries with the helpers below keeps the run
loop, the layout and the tests on the same keys. No foxglove import here, so the
run loop can use these with the NullLogger too.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

TF = "/tf"
CARVING_POINTS = "/carving/points"
FILTER_POINTS = "/filter/points"
ULTRASOUND_POINTS = "/ultrasound/points"
FIT_LINKS = "/fit/links"
PRBM_SHAPE = "/prbm/shape"
OBSERVER_SHAPE = "/observer/shape"
TRUTH_SHAPE = "/truth/shape"
# the body's centerline refined from the silhouettes (pipeline/centerline.py); replay places
# the chain on it, as it has no images to recompute it from
FIT_CENTERLINE = "/fit/centerline_refined"
FIT_METRICS = "/fit/metrics"
TIP = "/tip"
TIMING = "/timing"
LOG = "/log"
FIELD = "/field"
RESULT = "/result"

POINT_TOPICS = (CARVING_POINTS, FILTER_POINTS, ULTRASOUND_POINTS)
SHAPE_TOPICS = (FIT_LINKS, FIT_CENTERLINE, PRBM_SHAPE, OBSERVER_SHAPE, TRUTH_SHAPE)
SCALAR_TOPICS = (FIT_METRICS, TIP, TIMING)

# Colours of the shape topics in the 3-D panel (RGBA in [0, 1]).
SHAPE_COLORS: dict[str, tuple[float, float, float, float]] = {
    FIT_LINKS: (0.2, 0.6, 1.0, 1.0),
    FIT_CENTERLINE: (0.1, 0.9, 0.9, 1.0),
    PRBM_SHAPE: (1.0, 0.55, 0.1, 1.0),
    OBSERVER_SHAPE: (0.3, 0.85, 0.3, 1.0),
    TRUTH_SHAPE: (0.9, 0.9, 0.9, 0.8),
}


def camera_topics(camera: str) -> tuple[str, str, str]:
    """(image, mask, calibration) topics of a camera."""
    return f"/{camera}/image", f"/{camera}/mask", f"/{camera}/calibration"


def tip_scalars(
    tips_world: Mapping[str, np.ndarray], truth_tip_world: np.ndarray | None = None
) -> dict[str, float]:
    """``/tip`` keys: ``<est>_x_m``, ``<est>_y_m``, ``<est>_z_m`` and, with truth, ``<est>_err_mm``."""
    out: dict[str, float] = {}
    truth = (
        None
        if truth_tip_world is None
        else np.asarray(truth_tip_world, dtype=np.float64).reshape(3)
    )
    if truth is not None:
        out.update(
            {
                "truth_x_m": float(truth[0]),
                "truth_y_m": float(truth[1]),
                "truth_z_m": float(truth[2]),
            }
        )
    for est, tip in tips_world.items():
        p = np.asarray(tip, dtype=np.float64).reshape(3)
        out.update(
            {f"{est}_x_m": float(p[0]), f"{est}_y_m": float(p[1]), f"{est}_z_m": float(p[2])}
        )
        if truth is not None:
            out[f"{est}_err_mm"] = float(np.linalg.norm(p - truth) * 1e3)
    return out


def timing_scalars(timings_s: Mapping[str, float]) -> dict[str, float]:
    """``/timing`` keys: ``<stage>_ms``."""
    return {f"{k}_ms": 1e3 * float(v) for k, v in timings_s.items()}


def joint_angle_scalars(theta_rad: np.ndarray, prefix: str = "") -> dict[str, float]:
    """Joint angles (n, 2) rad as ``<prefix>theta<i>_x_deg`` / ``_y_deg`` (joints counted from 0)."""
    th = np.asarray(theta_rad, dtype=np.float64).reshape(-1, 2)
    out = {}
    for i, (ax, ay) in enumerate(th):
        out[f"{prefix}theta{i}_x_deg"] = math.degrees(ax)
        out[f"{prefix}theta{i}_y_deg"] = math.degrees(ay)
    return out


__all__ = [
    "CARVING_POINTS",
    "FIELD",
    "FILTER_POINTS",
    "FIT_CENTERLINE",
    "FIT_LINKS",
    "FIT_METRICS",
    "LOG",
    "OBSERVER_SHAPE",
    "POINT_TOPICS",
    "PRBM_SHAPE",
    "RESULT",
    "SCALAR_TOPICS",
    "SHAPE_COLORS",
    "SHAPE_TOPICS",
    "TF",
    "TIMING",
    "TIP",
    "TRUTH_SHAPE",
    "ULTRASOUND_POINTS",
    "camera_topics",
    "joint_angle_scalars",
    "timing_scalars",
    "tip_scalars",
]

# The magnet tip refined from the silhouettes (pipeline/tip.py): an image-stage output that
# replay, which has no images, reads back instead of recomputing.
TIP_REFINED_TOPIC = "/fit/tip_refined"
CENTERLINE_REFINED_TOPIC = FIT_CENTERLINE
# the same topic in run MCAPs of cathtrack 0.1 (British spelling); replay reads both
CENTERLINE_REFINED_TOPIC_V01 = "/fit/centreline_refined"
