"""Frozen dataclasses that stages exchange (DESIGN.md, "Stage contracts").

Everything is SI: m, rad, s, T, N, N·m, A·m². Arrays are NumPy float64 unless stated.
Names carry frames: ``*_world`` is in the workspace frame, ``*_base`` in the catheter base frame.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

Status = Literal["ok", "dropped"]
# A tracked frame's quality (issue 13): ``ok`` consistent with everything we know; ``degraded``
# usable but less certain (a refinement refused, a view disagreeing; its uncertainty says how
# much); ``suspect`` failed a consistency check (length, base, re-projection): the observers
# reject it and a controller should not act on it.
Quality = Literal["ok", "degraded", "suspect"]


@dataclass(frozen=True)
class Catheter:
    """A magnetically tipped catheter (thesis §2.1: 50 mm long, 2 mm thick, ring magnet at the tip).

    ``magnet_length_m = 0`` makes the magnet a point dipole at the tip. ``EI_Nm2`` is a number or
    a function of arc length s (m, 0 at the base). The optional stiffening law makes the bending
    moment ``M = EI(s) * kappa * (1 + stiffening_m2 * kappa**2)`` (kappa in 1/m), so that a cubic
    compliance model (thesis eq. 2.36) has something real to capture.
    The dipole moment points along the tip tangent.
    """

    length_m: float
    body_radius_m: float
    magnet_length_m: float
    magnet_radius_m: float
    dipole_Am2: float
    body_mass_per_m_kg: float
    magnet_mass_kg: float
    EI_Nm2: float | Callable[[np.ndarray], np.ndarray]
    stiffening_m2: float = 0.0

    def EI_at(self, s_m: np.ndarray | float) -> np.ndarray:
        """Bending stiffness (N·m²) at arc length ``s_m`` (m)."""
        s = np.asarray(s_m, dtype=np.float64)
        if callable(self.EI_Nm2):
            return np.broadcast_to(np.asarray(self.EI_Nm2(s), dtype=np.float64), s.shape).copy()
        return np.full(s.shape, float(self.EI_Nm2))

    @property
    def body_length_m(self) -> float:
        """Length of the flexible body, from the base to the magnet's proximal end."""
        return self.length_m - self.magnet_length_m


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of a synthetic frame."""

    centerline_world: np.ndarray  # (M, 3) m, base to tip
    tip_world: np.ndarray  # (3,) m
    field_acting_world: np.ndarray  # (3,) T, the field that actually acts (may lag the command)
    masks: Mapping[str, np.ndarray] | None = None  # exact silhouettes by camera (bool H×W)


@dataclass(frozen=True)
class Frame:
    """One acquisition: images by camera, the commanded field at the magnet, optional truth.

    Readers that deliver a point cloud instead of images (the BigMag tracker CSV) set
    ``cloud_world`` and leave ``images`` empty. A frame a reader could not load is yielded with
    ``status="dropped"`` and a ``reason`` when the reader is asked not to raise.
    """

    index: int
    t_ns: int
    images: Mapping[str, np.ndarray]
    field_world_T: np.ndarray  # (3,) T
    extra: Mapping[str, float] = field(default_factory=dict)  # optional frames.csv columns
    truth: FrameTruth | None = None
    cloud_world: np.ndarray | None = None  # (N, 3) m
    references: Mapping[str, np.ndarray] = field(default_factory=dict)  # e.g. tracker joints
    status: Status = "ok"
    reason: str = ""


@dataclass(frozen=True)
class Silhouettes:
    """Binary masks by camera (bool H×W, True = catheter) and a quality figure in [0, 1] each."""

    masks: Mapping[str, np.ndarray]
    quality: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Cloud:
    """World-frame points (N, 3) in m. ``indices`` (N, 3) are voxel indices when carved."""

    points_world: np.ndarray
    voxel_m: float
    indices: np.ndarray | None = None
    lo_m: np.ndarray | None = None  # grid origin corner (3,) when carved
    t_ns: np.ndarray | None = None  # per-point acquisition time (ultrasound slices)

    def __len__(self) -> int:
        return int(self.points_world.shape[0])


@dataclass(frozen=True)
class LinkFit:
    """Rigid-link model of a cloud (thesis §2.4, Fig. 2.10).

    ``theta`` holds two angles per joint in the PRBM's convention (rotations about the previous
    link's x and y axes, rad). Tip parameters: ``tip_x_m`` and ``tip_d_m`` are the thesis' x and
    d (tip position along and across the base axis), ``tip_alpha_rad`` its bending angle.
    """

    joints_world: np.ndarray  # (n+1, 3) m, base joint first, tip last
    directions_world: np.ndarray  # (n, 3) unit link directions
    theta: np.ndarray  # (n, 2) rad
    curvature_triple_per_m: np.ndarray  # (n-1,) circles through joint triples
    curvature_global_per_m: float  # one circle fitted through all joints
    tip_world: np.ndarray  # (3,) m
    tip_x_m: float
    tip_d_m: float
    tip_alpha_rad: float
    residual_rms_m: float = float("nan")
    curvature_breaks: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    # Dense centerline (M, 3) m the joints were placed on, its length, and the automatically
    # found curvature segments: break positions (arc length from the base, m) and the curvature
    # of each segment (1/m, one more than breaks). ``curvature_breaks`` holds the joint indices
    # nearest to the breaks.
    centerline_world: np.ndarray | None = None
    length_m: float = float("nan")
    break_s_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    segment_curvature_per_m: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class PrbmEstimate:
    """PRBM static equilibrium: joint angles (n, 2) rad, joint torques (n, 2) N·m, tip pose."""

    theta: np.ndarray
    tau: np.ndarray
    joints_world: np.ndarray  # (n+1, 3) m
    tip_world: np.ndarray  # (3,) m
    T_world_tip: np.ndarray  # (4, 4)
    converged: bool = True
    stable: bool = True
    iterations: int = 0


@dataclass(frozen=True)
class ObserverEstimate:
    """A fused estimate of joint angles (n, 2) rad with optional covariance and innovation."""

    theta: np.ndarray
    joints_world: np.ndarray
    tip_world: np.ndarray
    covariance: np.ndarray | None = None
    nis: float = float("nan")  # normalised innovation squared of this frame's update
    tip_covariance_m2: np.ndarray | None = None  # (3, 3) of tip_world, where known (EKF)


@dataclass(frozen=True)
class VisionOutput:
    """What the vision chain (pipeline/vision.py) keeps of one frame: small and picklable, so
    that batch workers can hand it to the sequence task."""

    index: int
    t_ns: int
    status: Status
    reason: str
    field_world_T: np.ndarray  # (3,) T as commanded (non-finite where the recording has none)
    gradient_force_world_N: np.ndarray | None = None
    fit: LinkFit | None = None
    cloud_world: np.ndarray | None = None  # filtered cloud, float32 (N, 3) m
    tip_refined_world: np.ndarray | None = None  # the silhouettes' tip (pipeline/tip.py)
    # the centerline refined against the silhouettes (pipeline/centerline.py), if any
    centerline_refined_world: np.ndarray | None = None
    truth_tip_world: np.ndarray | None = None
    truth_centerline_world: np.ndarray | None = None
    references: Mapping[str, np.ndarray] = field(default_factory=dict)
    timings_s: Mapping[str, float] = field(default_factory=dict)
    metrics: Mapping[str, float] = field(default_factory=dict)
    # (image, mask) by camera, kept only when asked (batch workers keep those of the frames
    # the run's MCAP shows, so that its sequence task logs them without decoding them again)
    previews: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None
    quality: Quality = "ok"  # of a tracked frame (status "ok"); see Quality
    quality_reason: str = ""  # why not "ok" ("; "-joined), empty when ok
    tip_cov_world_m2: np.ndarray | None = None  # (3, 3) covariance of the vision tip, m^2
    # the raw estimates behind tip_cov_world_m2's positive-part terms (pipeline/uncertainty.py
    # Nuisance), which the run pools over the frames (pipeline/vision.py pooled_tip_covariance)
    tip_nuisance: tuple = ()


@dataclass(frozen=True)
class FrameResult:
    """What the run keeps of a frame: per estimator, a tip (3,) in m; timings in s."""

    index: int
    t_ns: int
    status: Status
    reason: str = ""
    tips_world: Mapping[str, np.ndarray] = field(default_factory=dict)
    truth_tip_world: np.ndarray | None = None
    timings_s: Mapping[str, float] = field(default_factory=dict)
    metrics: Mapping[str, float] = field(default_factory=dict)
    joints_world: Mapping[str, np.ndarray] = field(default_factory=dict)  # per estimator (n+1, 3)
    quality: Quality = "ok"  # the frame's vision quality (VisionOutput.quality)
    quality_reason: str = ""
    # per estimator, the tip's covariance (3, 3) m^2 where the estimator gives one
    tips_cov_world_m2: Mapping[str, np.ndarray] = field(default_factory=dict)
