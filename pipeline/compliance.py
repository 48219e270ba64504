"""Joint stiffness ("compliance") identification from vision joint angles and the field
(thesis §2.8.3, eq. 2.35; cubic model eq. 2.36; temporal shift §3.4.1).

For every frame f the joint torques the recorded wrench produces at the *measured* angles are
``tau_f = J(theta_f)^T W_f`` (eq. 2.32-2.34; computed by :meth:`pipeline.prbm.Prbm.joint_torque`,
gravity and the gradient force included). Equilibrium says ``tau_f = K1 theta_f`` (eq. 2.7), or
``tau_f = K3 theta_f^3 + K1 theta_f`` with the cubic model (eq. 2.36). Stacking the frames gives
the thesis' block-diagonal system ``Theta C = J^T W`` with ``Theta`` of size [2 n m, 2 n] (one
column per joint and axis; two with the cubic model), solved with the Moore-Penrose pseudoinverse
(appendix .1). Because ``Theta`` is block-diagonal the solution separates per joint and axis; the
condition number of the whole stacked matrix is reported as the thesis did with ``cond``.

Naming: eq. 2.35 yields ``tau / theta``, a stiffness in N·m/rad (the thesis calls it compliance
and writes rad/(N·m)); we store the stiffness and its reciprocal, the compliance in rad/(N·m).

Delay: the vision angles trail the commanded field (thesis: finddelay gave ~19 frames). We
predict the angles from the commanded field with the PRBM's prior stiffness and take the lag
that maximises the correlation coefficient between prediction and measurement (mean removed,
all joints and axes together; a scale error in the prior does not move the peak), as
finddelay does.
Identification then pairs ``theta_vision[f]`` with ``field[f - delay]``.

Confidence intervals: a moving-block bootstrap over frames (blocks keep the serial correlation
of a recording), percentile intervals.

When the data cannot identify the stiffness, :func:`identify` says why, in a ``ValueError``
that starts with the reason: ``too few frames``, ``no magnetic torque`` (the field does not
bend the chain measurably, e.g. a field along the tip so that m x B = 0: the angles then do
not depend on the stiffness), or ``degenerate excitation`` (a field that does not change, so no
delay can be found; a joint axis whose angle does not vary beyond its noise, which a cubic law
cannot be fitted to).
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from pipeline.prbm import Prbm

FORMAT = "cathtrack-compliance/1"

# Fewest frame pairs (angles and field both finite, after the delay shift) identify() takes:
# one or two unknowns per joint axis and the delay, against noisy angles.
MIN_FRAMES = 10
# A field that bends the chain (at the prior stiffness) by less than this, or less than the
# angles' frame-to-frame noise, carries no torque information.
MIN_RESPONSE_RAD = 1e-6


@dataclass(frozen=True)
class ComplianceModel:
    """Identified joint stiffness per joint and axis, with its uncertainty.

    Usable wherever :meth:`pipeline.prbm.Prbm.from_catheter` takes ``compliance=``.
    """

    linear_Nm_per_rad: np.ndarray  # (n, 2) K1
    cubic_Nm_per_rad3: np.ndarray  # (n, 2) K3 (zeros for the linear model)
    model: str = "linear"  # "linear" | "cubic"
    ci95_linear_Nm_per_rad: np.ndarray | None = None  # (n, 2, 2) lower, upper
    ci95_cubic_Nm_per_rad3: np.ndarray | None = None  # (n, 2, 2)
    cond: float = float("nan")  # condition number of the stacked Theta matrix
    cond_per_joint: np.ndarray | None = None  # (n, 2)
    delay_frames: int = 0
    frames_used: int = 0
    residual_rms_Nm: float = float("nan")
    placement: str = "start"
    meta: dict = field(default_factory=dict)

    @property
    def n_links(self) -> int:
        return int(np.asarray(self.linear_Nm_per_rad).shape[0])

    @property
    def compliance_rad_per_Nm(self) -> np.ndarray:
        """The linear compliance 1/K1 (n, 2) rad/(N·m)."""
        return 1.0 / np.asarray(self.linear_Nm_per_rad)

    # -- files -------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        def lst(a):
            return None if a is None else np.asarray(a, dtype=float).tolist()

        return {
            "format": FORMAT,
            "model": self.model,
            "n_links": self.n_links,
            "placement": self.placement,
            "units": {
                "stiffness_linear": "N*m/rad",
                "stiffness_cubic": "N*m/rad^3",
                "compliance": "rad/(N*m)",
            },
            "axes": "per joint: [about x, about y] of the previous link (pipeline/kinematics.py)",
            "stiffness_linear_Nm_per_rad": lst(self.linear_Nm_per_rad),
            "stiffness_cubic_Nm_per_rad3": lst(self.cubic_Nm_per_rad3),
            "compliance_rad_per_Nm": lst(self.compliance_rad_per_Nm),
            "ci95_linear_Nm_per_rad": lst(self.ci95_linear_Nm_per_rad),
            "ci95_cubic_Nm_per_rad3": lst(self.ci95_cubic_Nm_per_rad3),
            "cond": float(self.cond),
            "cond_per_joint": lst(self.cond_per_joint),
            "delay_frames": int(self.delay_frames),
            "frames_used": int(self.frames_used),
            "residual_rms_Nm": float(self.residual_rms_Nm),
            "meta": self.meta,
        }

    def save(self, path: str | Path) -> None:
        """Write the YAML atomically (temporary file, then rename)."""
        from pipeline.io import atomic_write_text

        atomic_write_text(path, yaml.safe_dump(self.to_dict(), sort_keys=False))

    @classmethod
    def load(cls, path: str | Path) -> ComplianceModel:
        path = Path(path)
        try:
            d = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as e:
            raise ValueError(f"{path}: cannot read compliance YAML: {e}") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise ValueError(f"{path}: not a {FORMAT} file")

        def arr(key, shape=None):
            v = d.get(key)
            if v is None:
                return None
            a = np.asarray(v, dtype=np.float64)
            if shape is not None and a.shape != shape:
                raise ValueError(f"{path}: {key} has shape {a.shape}, expected {shape}")
            return a

        n = int(d.get("n_links", 0))
        K1 = arr("stiffness_linear_Nm_per_rad", (n, 2))
        if K1 is None:
            raise ValueError(f"{path}: stiffness_linear_Nm_per_rad is missing")
        K3 = arr("stiffness_cubic_Nm_per_rad3", (n, 2))
        return cls(
            linear_Nm_per_rad=K1,
            cubic_Nm_per_rad3=np.zeros_like(K1) if K3 is None else K3,
            model=str(d.get("model", "linear")),
            ci95_linear_Nm_per_rad=arr("ci95_linear_Nm_per_rad", (n, 2, 2)),
            ci95_cubic_Nm_per_rad3=arr("ci95_cubic_Nm_per_rad3", (n, 2, 2)),
            cond=float(d.get("cond", float("nan"))),
            cond_per_joint=arr("cond_per_joint", (n, 2)),
            delay_frames=int(d.get("delay_frames", 0)),
            frames_used=int(d.get("frames_used", 0)),
            residual_rms_Nm=float(d.get("residual_rms_Nm", float("nan"))),
            placement=str(d.get("placement", "start")),
            meta=dict(d.get("meta") or {}),
        )


# ----------------------------------------------------------------------------------------------


def _check_sequence(theta_vision, fields_world_T, n_links):
    th = np.asarray(theta_vision, dtype=np.float64)
    B = np.asarray(fields_world_T, dtype=np.float64)
    if th.ndim != 3 or th.shape[2] != 2:
        raise ValueError(f"theta_vision must have shape (F, n, 2), got {th.shape}")
    if th.shape[1] != n_links:
        raise ValueError(f"theta_vision has {th.shape[1]} joints but the model has {n_links}")
    if B.shape != (th.shape[0], 3):
        raise ValueError(f"fields_world_T must have shape ({th.shape[0]}, 3), got {B.shape}")
    return th, B


def joint_torques(
    model: Prbm,
    theta_vision: np.ndarray,
    fields_world_T: np.ndarray,
    gravity_world,
    T_world_base,
    gradient_forces_world_N: np.ndarray | None = None,
) -> np.ndarray:
    """``tau_f = J(theta_f)^T W_f`` (F, n, 2) N·m at the measured angles (NaN frames stay NaN)."""
    th, B = _check_sequence(theta_vision, fields_world_T, model.n_links)
    tau = np.full(th.shape, np.nan)
    for f in range(th.shape[0]):
        if not (np.all(np.isfinite(th[f])) and np.all(np.isfinite(B[f]))):
            continue
        grad = None if gradient_forces_world_N is None else gradient_forces_world_N[f]
        tau[f] = model.joint_torque(th[f], B[f], gravity_world, T_world_base, grad)[0]
    return tau


def fit_stiffness(
    theta: np.ndarray,
    tau: np.ndarray,
    cubic: bool = False,
    monotone_margin: float = 1.5,
    return_bounded: bool = False,
):
    """Least squares of eq. 2.35 / 2.36 per joint and axis over frames (NaN rows dropped).

    ``theta``, ``tau``: (F, n, 2). Returns ``K1 (n, 2)``, ``K3 (n, 2)``, ``cond`` (the stacked
    block-diagonal matrix), ``cond_per_joint (n, 2)`` and the torque residual RMS (N·m)
    (and, with ``return_bounded``, which cubic fits hit the monotonicity bound; 0 turns it off).
    """
    th = np.asarray(theta, dtype=np.float64)
    ta = np.asarray(tau, dtype=np.float64)
    ok = np.all(np.isfinite(th), axis=(1, 2)) & np.all(np.isfinite(ta), axis=(1, 2))
    th, ta = th[ok], ta[ok]
    n = th.shape[1]
    need = 2 if cubic else 1
    if th.shape[0] < need + 1:
        raise ValueError(
            f"too few frames: {th.shape[0]} valid, identification needs at least {need + 1}"
        )
    K1 = np.zeros((n, 2))
    K3 = np.zeros((n, 2))
    cpj = np.zeros((n, 2))
    bounded = np.zeros((n, 2), dtype=bool)
    svals = []
    sq = 0.0
    for i in range(n):
        for a in range(2):
            x = th[:, i, a]
            X = np.stack([x, x**3], axis=1) if cubic else x[:, None]
            s = np.linalg.svd(X, compute_uv=False)
            if s[-1] <= 1e-14 * max(s[0], 1e-300):
                raise ValueError(
                    f"degenerate excitation: joint {i} axis {'xy'[a]}: the angles do not vary; "
                    "its stiffness is not identifiable"
                )
            coef = np.linalg.pinv(X) @ ta[:, i, a]  # Moore-Penrose (appendix .1)
            if cubic and monotone_margin > 0:
                # A softening cubic (K3 < 0, as the thesis found, eq. 3.7) makes the spring torque
                # fall past |theta| = sqrt(K1 / (3 |K3|)): the model then folds (loses
                # stability) inside the range it is used in. Keep the spring monotone up to
                # margin x the largest observed angle: on the bound K3 = -K1 / (3 a^2), refit K1.
                amax = monotone_margin * np.abs(x).max()
                if coef[1] < -coef[0] / (3 * amax**2):
                    z = x - x**3 / (3 * amax**2)
                    k1 = float(z @ ta[:, i, a] / (z @ z))
                    coef = np.array([k1, -k1 / (3 * amax**2)])
                    bounded[i, a] = True
            K1[i, a] = coef[0]
            if cubic:
                K3[i, a] = coef[1]
            cpj[i, a] = s[0] / s[-1]
            svals.extend(s.tolist())
            sq += float(np.sum((X @ coef - ta[:, i, a]) ** 2))
    cond = max(svals) / min(svals)
    res = float(np.sqrt(sq / (th.shape[0] * 2 * n)))
    if return_bounded:
        return K1, K3, cond, cpj, res, bounded
    return K1, K3, cond, cpj, res


def estimate_delay(predicted: np.ndarray, measured: np.ndarray, max_lag: int) -> int:
    """Frames by which ``measured`` (F, ...) trails ``predicted`` (F, ...), 0..max_lag.

    The lag of the largest correlation coefficient between the mean-removed overlaps, all
    coordinates together (MATLAB's finddelay on the stacked channels).
    """
    p = np.asarray(predicted, dtype=np.float64).reshape(len(predicted), -1)
    m = np.asarray(measured, dtype=np.float64).reshape(len(measured), -1)
    if p.shape != m.shape:
        raise ValueError(f"predicted {p.shape} and measured {m.shape} differ in shape")
    F = p.shape[0]
    max_lag = int(min(max_lag, F - 3))
    if max_lag < 0:
        raise ValueError(f"need more frames to estimate a delay, got {F}")
    best, best_c = 0, -np.inf
    for d in range(max_lag + 1):
        x, y = p[: F - d], m[d:]
        ok = np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(y), axis=1)
        if ok.sum() < 3:
            continue
        x, y = x[ok] - x[ok].mean(0), y[ok] - y[ok].mean(0)
        # Pearson correlation over all coordinates of the overlap: 1 for an exact shifted copy
        # (an unnormalised sum would favour lags whose overlap happens to vary more).
        c = float(np.sum(x * y)) / max(float(np.sqrt(np.sum(x * x) * np.sum(y * y))), 1e-300)
        if c > best_c:
            best, best_c = d, c
    return best


def shift_pairs(theta_vision: np.ndarray, fields_world_T: np.ndarray, delay: int, extra=None):
    """Pair ``theta_vision[f]`` with ``fields[f - delay]`` (frames f >= delay)."""
    d = int(delay)
    if d < 0:
        raise ValueError(f"delay must be >= 0 frames, got {delay}")
    if d == 0:
        return theta_vision, fields_world_T, extra
    ex = None if extra is None else extra[:-d]
    return theta_vision[d:], fields_world_T[:-d], ex


def _block_bootstrap_indices(rng, F: int, block: int) -> np.ndarray:
    starts = rng.integers(0, F - block + 1, size=int(np.ceil(F / block)))
    return (starts[:, None] + np.arange(block)[None, :]).reshape(-1)[:F]


def refine_output_error(
    model: Prbm,
    theta_vision: np.ndarray,
    fields_world_T: np.ndarray,
    gravity_world,
    T_world_base,
    gradient_forces_world_N,
    K1: np.ndarray,
    K3: np.ndarray,
    cubic: bool,
    monotone_margin: float = 1.5,
    max_nfev: int = 40,
):
    """Output-error identification: the stiffness whose PRBM equilibria best match the vision
    angles, ``min sum rho(theta_PRBM(K; W_f) - theta_vision_f)`` with a soft-L1 loss scaled by
    the robust (MAD) spread of the residuals, started from the equation-error solution.

    Parameters: ``log K1`` per joint and axis (and ``K3``, bounded to keep the spring monotone
    like :func:`fit_stiffness`). Returns ``K1, K3, ci95_K1, ci95_K3, info``; the intervals are
    the Gauss-Newton ones from the Jacobian at the solution (optimistic when residuals are
    serially correlated).
    """
    from scipy.optimize import least_squares

    th = np.asarray(theta_vision, dtype=np.float64)
    B = np.asarray(fields_world_T, dtype=np.float64)
    grad = None if gradient_forces_world_N is None else np.asarray(gradient_forces_world_N, float)
    # A frame without a finite field (or gradient force) has no equilibrium to compare: it is
    # left out of the solves (the sequence warm-starts across it) and of the residuals.
    known = np.all(np.isfinite(B), axis=1)
    if grad is not None:
        known &= np.all(np.isfinite(grad), axis=1)
    B, grad = B[known], None if grad is None else grad[known]
    ok = np.all(np.isfinite(th[known]), axis=(1, 2))
    th = th[known]
    m = 2 * model.n_links
    amax = monotone_margin * np.nanmax(np.abs(th[ok]).reshape(-1, m), axis=0)
    # A joint axis that barely moves in a short recording is not identifiable: its log K
    # would run off to +-inf. Keep log K1 within two decades of the chain's prior stiffness
    # (physics from EI), and start from the prior where the equation-error fit is not positive.
    prior = np.asarray(model.stiffness.linear_Nm_per_rad, dtype=np.float64).reshape(-1)
    K1 = np.asarray(K1, dtype=np.float64).reshape(-1)
    K1 = np.clip(np.where(K1 > 0, K1, prior), prior / 99.0, prior * 99.0)
    K3 = np.asarray(K3, dtype=np.float64).reshape(-1)

    def stiff(p):
        k1 = np.exp(p[:m])
        k3 = p[m:] if cubic else np.zeros(m)
        return type(model.stiffness)(k1.reshape(-1, 2), k3.reshape(-1, 2))

    def resid(p):
        mdl = model.with_stiffness(stiff(p))
        pred, _, _ = mdl.solve_sequence(B, gravity_world, T_world_base, grad)
        return (pred[ok] - th[ok]).reshape(-1)

    p0 = np.log(K1)
    lo, hi = np.log(prior / 100.0), np.log(prior * 100.0)
    if cubic:
        k3_lo = -K1 / (3 * amax**2) if monotone_margin > 0 else np.full(m, -np.inf)
        p0 = np.concatenate([p0, np.maximum(K3, k3_lo * 0.999)])
        lo = np.concatenate([lo, k3_lo])
        hi = np.concatenate([hi, np.full(m, np.inf)])
    r0 = resid(p0)
    if not np.all(np.isfinite(r0)):
        raise ValueError(
            "output-error identification: the PRBM has no finite equilibrium at the "
            "equation-error stiffness, its start; use method='pinv'"
        )
    # Two rounds: the robust scale of the start (equation-error) residuals is inflated by its
    # bias; the second round uses the scale of the first round's residuals.
    # The finite-difference Jacobian's columns (a whole-sequence PRBM solve each, ~70 ms on
    # 1640 frames, in a nogil kernel) on threads: the same columns in the same order.
    from concurrent.futures import ThreadPoolExecutor

    from pipeline.carving import default_threads

    x = p0
    with ThreadPoolExecutor(default_threads(), thread_name_prefix="cathtrack-jac") as pool:
        for _ in range(2):
            r = resid(x)
            scale = max(1.4826 * float(np.median(np.abs(r - np.median(r)))), 1e-6)
            # np.errstate: an axis the data hardly constrain has a ~0 Jacobian column, and
            # x_scale="jac" then overflows scipy's trust-region intersection (a harmless inf:
            # the box clips the step); such an axis ends on the box and is named in the info
            try:
                with np.errstate(over="ignore"):
                    sol = least_squares(
                        resid,
                        x,
                        bounds=(lo, hi),
                        loss="soft_l1",
                        f_scale=scale,
                        x_scale="jac",
                        max_nfev=max_nfev,
                        workers=pool.map,
                    )
            except ValueError as e:
                # a finite-difference column whose solves diverged (NaN angles): scipy's own
                # words ("array must not contain infs or NaNs") would tell a user nothing
                if "inf" not in str(e).lower():
                    raise
                raise ValueError(
                    "output-error identification: the PRBM has no equilibrium in some frames "
                    "at stiffnesses near the fit's path, so the vision angles match no stiffness "
                    "there (frames where the vision is wrong or a field that the model cannot "
                    "follow); check the flagged frames, or use method='pinv'"
                ) from None
            x = sol.x
    K1n = np.exp(sol.x[:m])
    K3n = sol.x[m:] if cubic else np.zeros(m)
    ci1 = ci3 = None
    try:
        J = sol.jac
        s2 = float(np.mean(np.minimum(sol.fun**2, (3 * scale) ** 2)))
        cov = np.linalg.pinv(J.T @ J) * s2
        sd = np.sqrt(np.clip(np.diag(cov), 0, None))
        # The interval of log K1, cut to the box the fit is held in (a joint axis the data
        # hardly constrain has a huge sd: its interval is the box, not an overflow of exp).
        log_lo = np.clip(sol.x[:m] - 1.96 * sd[:m], lo[:m], hi[:m])
        log_hi = np.clip(sol.x[:m] + 1.96 * sd[:m], lo[:m], hi[:m])
        ci1 = np.stack([np.exp(log_lo), np.exp(log_hi)], -1).reshape(-1, 2, 2)
        if cubic:
            ci3 = np.stack([K3n - 1.96 * sd[m:], K3n + 1.96 * sd[m:]], -1).reshape(-1, 2, 2)
    except np.linalg.LinAlgError:
        pass
    info = {
        "output_error_rms_rad_before": float(np.sqrt(np.mean(r0**2))),
        "output_error_rms_rad": float(np.sqrt(np.mean(sol.fun**2))),
        "output_error_robust_scale_rad": scale,
        "output_error_evaluations": int(sol.nfev),
        # joint axes whose log K1 ended on the box (two decades from the prior): not
        # identified by these data, their stiffness is the box's
        "output_error_at_box_edge": [
            f"joint {i // 2 + 1} axis {'xy'[i % 2]}"
            for i in range(m)
            if min(sol.x[i] - lo[i], hi[i] - sol.x[i]) < 1e-3
        ],
    }
    return K1n.reshape(-1, 2), K3n.reshape(-1, 2), ci1, ci3, info


def _angle_noise_rad(theta: np.ndarray) -> np.ndarray:
    """The angles' frame-to-frame scatter (rad) per joint axis (n, 2): the standard deviation
    of first differences over consecutive finite frames, / sqrt(2) (white noise doubles in a
    difference; slow motion hardly enters). 0 without two consecutive frames."""
    d = np.diff(theta, axis=0)
    ok = np.all(np.isfinite(d), axis=(1, 2))
    if ok.sum() < 2:
        return np.zeros(theta.shape[1:])
    return np.std(d[ok], axis=0) / np.sqrt(2.0)


def _no_torque_reason(model: Prbm, theta0: np.ndarray, B: np.ndarray, T_world_base) -> str:
    """Why the field exerts no torque: zero, no dipole, along the tip's axis, or too weak."""
    b = np.linalg.norm(B, axis=1)
    if model.dipole_Am2 == 0:
        return "the catheter has no magnetic dipole"
    if not np.any(b > 0):
        return "the field is zero in every frame"
    # the angle between the field and the tip of the shape without the field's torque
    angles = [
        np.degrees(np.arccos(np.clip(model.tip_pose(th, T_world_base)[:3, 2] @ Bf / bf, -1, 1)))
        for th, Bf, bf in zip(theta0, B, b, strict=True)
        if bf > 0
    ]
    worst = float(min(max(angles), 180.0 - min(angles)))
    if worst < 1.0:
        return f"the field lies along the tip's axis in every frame (within {worst:.2g} deg: m x B = 0)"
    return f"the field is too weak (at most {1e3 * b.max():.3g} mT)"


def _check_identifiable(model, th, B, gravity_world, T_world_base, grad, auto_delay, min_frames):
    """Refuse data that cannot identify the stiffness, with the reason (module docstring).

    Returns the prior's predicted angles (F, n, 2; NaN in frames without a finite field), for
    the delay estimate, and the angles' noise per joint axis.
    """
    finite_B = np.all(np.isfinite(B), axis=1)
    if grad is not None:  # a frame whose gradient force is not finite has no known load either
        finite_B &= np.all(np.isfinite(grad), axis=1)
    valid = np.all(np.isfinite(th), axis=(1, 2)) & finite_B
    if valid.sum() < min_frames:
        raise ValueError(
            f"too few frames: {int(valid.sum())} with finite angles and field; "
            f"identification needs at least {min_frames}"
        )
    noise = _angle_noise_rad(th)
    floor = max(float(noise.max()), MIN_RESPONSE_RAD)
    g = None if grad is None else grad[finite_B]
    pred, _, _ = model.solve_sequence(B[finite_B], gravity_world, T_world_base, g)
    unloaded, _, _ = model.solve_sequence(np.zeros((int(finite_B.sum()), 3)), gravity_world,
                                          T_world_base, g)  # fmt: skip
    bend = float(np.abs(pred - unloaded).max())
    if bend <= floor:
        why = _no_torque_reason(model, unloaded, B[finite_B], T_world_base)
        raise ValueError(
            f"no magnetic torque: {why}; the field bends the chain by at most {bend:.2g} rad "
            f"(prior stiffness), not more than the angles' noise ({float(noise.max()):.2g} rad), "
            "so the angles do not depend on the stiffness: the recording needs a field across "
            "the tip"
        )
    if auto_delay:
        spread = float(np.sqrt(np.mean((pred - pred.mean(axis=0)) ** 2)))
        if spread <= floor:
            raise ValueError(
                "degenerate excitation: the field is nearly the same in every frame (the shape it "
                f"predicts varies by {spread:.2g} rad RMS, not more than the angles' noise "
                f"{float(noise.max()):.2g} rad), so the delay between field and shape cannot be "
                "estimated: give it (delay=N frames, `cathtrack identify --delay N`) or record a "
                "field that moves"
            )
    predicted = np.full(th.shape, np.nan)
    predicted[finite_B] = pred
    return predicted, noise


def _check_cubic_excitation(th_ok: np.ndarray, noise: np.ndarray) -> None:
    """The cubic law (eq. 2.36) separates K1 from K3 only over a range of angles: each joint
    axis must vary by more than twice its frame-to-frame noise."""
    spread = np.std(th_ok, axis=0)
    for i, a in zip(*np.nonzero(spread <= np.maximum(2.0 * noise, MIN_RESPONSE_RAD)), strict=True):
        raise ValueError(
            f"degenerate excitation: joint {i} axis {'xy'[a]}: its angle varies by "
            f"{spread[i, a]:.2g} rad RMS, not more than twice its noise ({noise[i, a]:.2g} rad); "
            "the cubic law needs angles over a range (identify the linear one)"
        )


def identify(
    model: Prbm,
    theta_vision: np.ndarray,
    fields_world_T: np.ndarray,
    gravity_world,
    T_world_base,
    gradient_forces_world_N: np.ndarray | None = None,
    cubic: bool = False,
    delay: int | str = "auto",
    max_delay: int = 60,
    bootstrap: int = 200,
    block_frames: int | None = None,
    seed: int = 0,
    monotone_margin: float = 1.5,
    method: str = "pinv",
    min_frames: int = MIN_FRAMES,
) -> ComplianceModel:
    """Identify joint stiffness from a recording's vision angles (F, n, 2) and fields (F, 3).

    ``model`` gives the chain (it must be the vision fitter's chain: same number of links, the
    thesis' ``start`` placement) and, for the delay estimate, the prior stiffness.
    ``delay="auto"`` estimates it by cross-correlation; an int imposes it.
    ``monotone_margin``: cubic fits keep the spring torque increasing up to this multiple of
    the largest observed angle (see :func:`fit_stiffness`; 0 gives the thesis' free fit).
    ``method``: ``"pinv"`` is the thesis' equation-error fit (eq. 2.35); ``"output"`` starts
    there and refines by :func:`refine_output_error` (angles predicted by the PRBM against the
    vision angles, robust loss): unbiased by vision noise in the regressor and robust to the
    fitter's outliers. Its intervals come from the Jacobian (no bootstrap).

    Raises ``ValueError`` naming the reason when the data cannot identify the stiffness (too
    few frames, no magnetic torque, degenerate excitation; see the module docstring).
    """
    if method not in ("pinv", "output"):
        raise ValueError(f"method must be 'pinv' or 'output', got {method!r}")
    th, B = _check_sequence(theta_vision, fields_world_T, model.n_links)
    grad = (
        None
        if gradient_forces_world_N is None
        else np.asarray(gradient_forces_world_N, dtype=np.float64)
    )
    auto = delay == "auto"
    # Frames without a finite field (a lab recording's gaps) take no part: the delay estimate
    # correlates the others, and their pairs are left out of the fit.
    pred, noise = _check_identifiable(
        model, th, B, gravity_world, T_world_base, grad, auto, min_frames
    )
    d = estimate_delay(pred, th, max_delay) if auto else int(delay)
    th_s, B_s, grad_s = shift_pairs(th, B, d, grad)
    tau = joint_torques(model, th_s, B_s, gravity_world, T_world_base, grad_s)
    ok = np.all(np.isfinite(th_s), axis=(1, 2)) & np.all(np.isfinite(tau), axis=(1, 2))
    if ok.sum() < min_frames:
        raise ValueError(
            f"too few frames: {int(ok.sum())} with finite angles and field after the {d}-frame "
            f"delay shift; identification needs at least {min_frames}"
        )
    th_ok, tau_ok = th_s[ok], tau[ok]
    if cubic:
        _check_cubic_excitation(th_ok, noise)
    K1, K3, cond, cpj, res, bounded = fit_stiffness(
        th_s, tau, cubic, monotone_margin, return_bounded=True
    )
    F = th_ok.shape[0]
    ci1 = ci3 = None
    extra = {}
    if method == "output":
        K1, K3, ci1, ci3, extra = refine_output_error(
            model, th_s, B_s, gravity_world, T_world_base, grad_s, K1, K3, cubic, monotone_margin
        )
        bootstrap = 0
    if bootstrap > 0 and F >= 10:
        rng = np.random.default_rng(seed)
        block = int(block_frames) if block_frames else max(1, round(F ** (1 / 3)))
        block = min(block, F)
        samples1, samples3 = [], []
        for _ in range(int(bootstrap)):
            idx = _block_bootstrap_indices(rng, F, block)
            try:
                k1, k3, *_ = fit_stiffness(th_ok[idx], tau_ok[idx], cubic, monotone_margin)
            except ValueError:
                continue
            samples1.append(k1)
            samples3.append(k3)
        if samples1:
            s1 = np.array(samples1)
            ci1 = np.stack(
                [np.percentile(s1, 2.5, axis=0), np.percentile(s1, 97.5, axis=0)], axis=-1
            )
            if cubic:
                s3 = np.array(samples3)
                ci3 = np.stack(
                    [np.percentile(s3, 2.5, axis=0), np.percentile(s3, 97.5, axis=0)], axis=-1
                )
    return ComplianceModel(
        linear_Nm_per_rad=K1,
        cubic_Nm_per_rad3=K3,
        model="cubic" if cubic else "linear",
        ci95_linear_Nm_per_rad=ci1,
        ci95_cubic_Nm_per_rad3=ci3,
        cond=cond,
        cond_per_joint=cpj,
        delay_frames=d,
        frames_used=F,
        residual_rms_Nm=res,
        placement=model.placement,
        meta={
            "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
            "tool": "cathtrack identify",
            "cubic_bounded_for_monotone_spring": bounded.tolist() if cubic else None,
            "method": method,
            **extra,
        },
    )
