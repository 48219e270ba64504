"""The rigid-link chain as a :class:`~pipeline.types.LinkFit`: from joints, from a centerline
(joints at equal arc length, thesis §2.4), with a better tip, and the moving average of the
joints of successive fits (thesis §2.6.2, eq. 2.3). Joint angles use the PRBM convention of
:mod:`pipeline.kinematics` (the one place it is defined)."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from pipeline.config import FittingConfig
from pipeline.fitting.geometry import check_T, circle_radius
from pipeline.fitting.kernels import not_a_knot_spline_nb
from pipeline.fitting.kernels_linkfit import joint_terms_nb, residual_terms_nb
from pipeline.fitting.segments import curvature_segments
from pipeline.kinematics import theta_from_joints
from pipeline.types import LinkFit

_ROTATION_OK: bytes = b""  # the last base pose theta_from_joints' check accepted


def _check_rotation(T: np.ndarray) -> None:
    """kinematics' check that T's rotation block is a proper rotation (ValueError), by a
    2-joint theta_from_joints; once per base pose: the pose is fixed for a recording."""
    global _ROTATION_OK
    key = T.tobytes()
    if key != _ROTATION_OK:
        theta_from_joints(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]), T)
        _ROTATION_OK = key


def with_tip(fit: LinkFit, tip_world: np.ndarray, T_world_base: np.ndarray) -> LinkFit:
    """The fit with its last joint moved to a better tip estimate (e.g. from the silhouettes,
    pipeline/tip.py); link directions, angles and tip parameters follow, the centerline stays."""
    J = np.array(fit.joints_world, dtype=np.float64)
    J[-1] = np.asarray(tip_world, dtype=np.float64).reshape(3)
    return linkfit_from_joints(
        J,
        T_world_base,
        centerline_world=fit.centerline_world,
        break_s_m=fit.break_s_m,
        segment_curvature_per_m=fit.segment_curvature_per_m,
        residual_rms_m=fit.residual_rms_m,
    )


def linkfit_from_joints(
    joints_world: np.ndarray,
    T_world_base: np.ndarray | None = None,
    *,
    centerline_world: np.ndarray | None = None,
    break_s_m: np.ndarray | None = None,
    segment_curvature_per_m: np.ndarray | None = None,
    residual_rms_m: float = float("nan"),
    _steps_m: np.ndarray | None = None,
) -> LinkFit:
    """A :class:`LinkFit` (directions, theta, curvature, tip parameters) from joints (n+1, 3).

    ``_steps_m``: internal, the centerline's step lengths when the caller has them."""
    T = check_T(T_world_base)
    J = np.asarray(joints_world, dtype=np.float64)
    if J.ndim != 2 or J.shape[1] != 3 or J.shape[0] < 2 or not np.all(np.isfinite(J)):
        raise ValueError(f"joints_world must be finite with shape (n+1, 3), n >= 1; got {J.shape}")
    J = np.ascontiguousarray(J)
    # compiled (kernels_linkfit: the norms, directions, Menger curvatures, the joint angles'
    # loop of kinematics.theta_from_joints and the tip parameters, ~0.45 ms of small NumPy
    # calls before; the same bits)
    R = np.ascontiguousarray(T[:3, :3])
    ok, L, dirs, k_tri, theta, x, d, a = joint_terms_nb(J, R, np.ascontiguousarray(T[:3, 3]))
    if not ok:
        raise ValueError("joints_world: two consecutive joints coincide")
    _check_rotation(T)
    if J.shape[0] >= 3:
        r = circle_radius(J)
        k_glob = 0.0 if not np.isfinite(r) else 1.0 / r
    else:
        k_glob = 0.0
    # x, d, a: about the calibrated insertion axis (origin and +z of T_world_base), not the
    # fitted first joint as in the thesis (.2.5): the axis is fixed by the inserter, the first
    # joint is noisy (geometry.tip_parameters, compiled above)
    breaks = np.zeros(0) if break_s_m is None else np.asarray(break_s_m, dtype=np.float64)
    s_j = np.concatenate([[0.0], np.cumsum(L)])
    brk_idx = np.array([int(np.argmin(np.abs(s_j - b))) for b in breaks], dtype=int)
    return LinkFit(
        joints_world=J,
        directions_world=dirs,
        theta=theta,
        curvature_triple_per_m=k_tri,
        curvature_global_per_m=float(k_glob),
        tip_world=J[-1].copy(),
        tip_x_m=x,
        tip_d_m=d,
        tip_alpha_rad=a,
        residual_rms_m=float(residual_rms_m),
        curvature_breaks=brk_idx,
        centerline_world=centerline_world,
        length_m=float(
            (
                np.linalg.norm(np.diff(centerline_world, axis=0), axis=1).sum()
                if _steps_m is None
                else _steps_m.sum()
            )
            if centerline_world is not None
            else L.sum()
        ),
        break_s_m=breaks,
        segment_curvature_per_m=(
            np.zeros(0) if segment_curvature_per_m is None else np.asarray(segment_curvature_per_m)
        ),
    )


# --------------------------------------------------------------------------- curvature breaks


def linkfit_from_centerline(
    centerline_world: np.ndarray,
    config: FittingConfig | None = None,
    T_world_base: np.ndarray | None = None,
    *,
    bandwidth_m: float | None = None,
) -> LinkFit:
    """The rigid-link chain of a centerline (K, 3) world m, base first: joints at equal arc
    length (``config.n_links`` or automatic), the chain's residual, curvature breaks.

    ``bandwidth_m``: the smoothing half-width the centerline was made with (sets the shortest
    piece of constant curvature the break detector accepts); default ``config.bandwidth_m``.
    Raises ValueError on a centerline that is not finite or has repeated points.
    """
    cfg = config or FittingConfig()
    T = check_T(T_world_base)
    C = np.asarray(centerline_world, dtype=np.float64)
    if C.ndim != 2 or C.shape[1] != 3 or C.shape[0] < 4 or not np.all(np.isfinite(C)):
        raise ValueError(f"centerline_world must be finite with shape (K >= 4, 3); got {C.shape}")
    h = cfg.bandwidth_m if bandwidth_m is None else float(bandwidth_m)
    step = np.linalg.norm(np.diff(C, axis=0), axis=1)
    if np.any(step <= 1e-12):  # a spline needs increasing arc length
        C = np.vstack([C[:1], C[1:][step > 1e-12]])
        if C.shape[0] < 4:
            raise ValueError("centerline_world: fewer than 4 distinct points")
        step = np.linalg.norm(np.diff(C, axis=0), axis=1)
    u = np.concatenate([[0.0], np.cumsum(step)])
    C = np.ascontiguousarray(C)

    def spline(t):
        # SciPy's CubicSpline(u, C, axis=0) (not-a-knot), compiled: its build alone cost
        # ~0.4 ms for the six joints (kernels.not_a_knot_spline_nb; the same to rounding)
        return not_a_knot_spline_nb(u, C, np.ascontiguousarray(t, dtype=np.float64))

    S = float(u[-1])
    # 5. Joints at equal arc length on the centerline.
    n = (
        _n_links_auto(spline, S, cfg.auto_tolerance_m, cfg.n_links_max)
        if cfg.n_links == "auto"
        else int(cfg.n_links)
    )
    J = spline(np.linspace(0.0, S, n + 1))
    # model error of the chain: centerline samples against their link (compiled,
    # kernels_linkfit.residual_terms_nb: the same bits; the mean stays NumPy's pairwise sum)
    resid = float(np.sqrt(np.mean(residual_terms_nb(J, C, u))))
    brk, kseg = (np.zeros(0), np.zeros(0))
    if cfg.detect_breaks:
        brk, kseg = curvature_segments(
            C, cfg.break_tol_rad, cfg.break_max, min_len_m=4 * h / 3, margin_m=h
        )
    return linkfit_from_joints(
        J,
        T,
        centerline_world=C,
        break_s_m=brk,
        segment_curvature_per_m=kseg,
        residual_rms_m=resid,
        _steps_m=step,
    )


def _n_links_auto(spline, S: float, tol: float, n_max: int) -> int:
    """The fewest links (<= ``n_max``) whose chain on ``spline`` (arc length 0..S) stays within
    ``tol`` of it."""
    u = np.linspace(0.0, S, max(200, int(S / 1e-4)))
    C = spline(u)
    for n in range(1, n_max + 1):
        J = spline(np.linspace(0.0, S, n + 1))
        i = np.minimum((u / S * n).astype(int), n - 1)
        a, b = J[i], J[i + 1]
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", C - a, ab) / np.einsum("ij,ij->i", ab, ab), 0, 1)
        dev = np.linalg.norm(C - (a + t[:, None] * ab), axis=1).max()
        if dev <= tol:
            return n
    return n_max


def moving_average(x: np.ndarray, window: int, mode: str = "centred") -> np.ndarray:
    """Moving average along axis 0 (thesis eq. 2.3), ends with shrunk windows.

    ``causal``: y(n) = mean of x(n-M+1..n) (real time). ``centred``: MATLAB ``movmean``: M/2
    samples before and M/2-1 after for even M, (M-1)/2 on each side for odd M.
    """
    X = np.asarray(x, dtype=np.float64)
    if window < 1:
        raise ValueError(f"moving-average window must be >= 1, got {window}")
    F = X.shape[0]
    if mode == "causal":
        before, after = window - 1, 0
    elif mode == "centred":
        before, after = window // 2, (window - 1) // 2
    else:
        raise ValueError(f"moving-average mode must be 'causal' or 'centred', got {mode!r}")
    c = np.concatenate([np.zeros((1, *X.shape[1:])), np.cumsum(X, axis=0)])
    i = np.arange(F)
    lo, hi = np.maximum(i - before, 0), np.minimum(i + after, F - 1) + 1
    shape = (F,) + (1,) * (X.ndim - 1)
    return (c[hi] - c[lo]) / (hi - lo).reshape(shape)


class JointMovingAverage:
    """Moving average of the joints of successive fits (thesis §2.6.2 and §3.2.3).

    ``update(fit)`` is the causal filter for real time (mean of the last ``window`` fits);
    ``filter(fits)`` filters a whole sequence offline (``mode="centred"`` is MATLAB's movmean).
    Derived quantities (theta, curvature, x, d, alpha) are recomputed from the averaged joints.
    A change in the number of joints restarts the window; ``None`` (a dropped frame) is skipped.
    """

    def __init__(self, window: int, mode: str = "causal", T_world_base: np.ndarray | None = None):
        if window < 1:
            raise ValueError(f"moving-average window must be >= 1, got {window}")
        if mode not in ("causal", "centred"):
            raise ValueError(f"moving-average mode must be 'causal' or 'centred', got {mode!r}")
        self.window, self.mode, self.T = window, mode, check_T(T_world_base)
        self._hist: deque[np.ndarray] = deque(maxlen=window)

    def reset(self) -> None:
        self._hist.clear()

    def _rebuild(self, fit: LinkFit, J: np.ndarray) -> LinkFit:
        return linkfit_from_joints(
            J,
            self.T,
            centerline_world=fit.centerline_world,
            break_s_m=fit.break_s_m,
            segment_curvature_per_m=fit.segment_curvature_per_m,
            residual_rms_m=fit.residual_rms_m,
        )

    def update(self, fit: LinkFit) -> LinkFit:
        J = np.asarray(fit.joints_world)
        if self._hist and self._hist[-1].shape != J.shape:
            self._hist.clear()
        self._hist.append(J)
        if len(self._hist) == 1:
            return fit
        return self._rebuild(fit, np.mean(np.stack(self._hist), axis=0))

    def filter(self, fits: Sequence[LinkFit | None]) -> list[LinkFit | None]:
        if self.mode == "causal":
            self.reset()
            return [None if f is None else self.update(f) for f in fits]
        out: list[LinkFit | None] = list(fits)
        idx = [i for i, f in enumerate(fits) if f is not None]
        # runs of equal joint count are filtered independently
        runs: list[list[int]] = []
        for i in idx:
            if runs and fits[runs[-1][-1]].joints_world.shape == fits[i].joints_world.shape:
                runs[-1].append(i)
            else:
                runs.append([i])
        for run in runs:
            Js = np.stack([fits[i].joints_world for i in run])
            Ja = moving_average(Js, self.window, "centred")
            for k, i in enumerate(run):
                out[i] = self._rebuild(fits[i], Ja[k])
        return out
