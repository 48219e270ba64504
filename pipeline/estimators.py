"""The model-based estimators of a run, named as in the thesis where they exist (§2.8, §3.4).

Each estimator turns the field of a frame (and, for the observers, the vision joint angles)
into a tip position, in frame order, keeping its own state (warm starts, observer state):

| name              | thesis  | what                                                              |
| ----------------- | ------- | ----------------------------------------------------------------- |
| `prbm_initial`    | ModelG  | 3-joint PRBM, joints at link starts, the thesis' initial stiffness |
| `prbm_physics`    | -       | PRBM with joints at mid-link and stiffness from EI (no data used)  |
| `prbm_identified` | ModelS  | linear stiffness identified from vision (eq. 2.35), delay-shifted  |
| `prbm_cubic`      | ModelSK | cubic stiffness law identified from vision (eq. 2.36)              |
| `luenberger`      | ModelL  | Luenberger observer on the identified PRBM (eq. 2.43-2.46)         |
| `ekf`             | -       | EKF fusing the identified PRBM with the vision angles              |

Identification runs on the recording's own vision angles unless a compliance file is given
(``[prbm] compliance_file``, written by ``cathtrack identify``). Like stages, this module does
not import the vision stages: the run hands it fitted ``LinkFit`` objects.
"""

from __future__ import annotations

import bisect
import copy
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from pipeline.compliance import ComplianceModel, identify
from pipeline.config import Config
from pipeline.kinematics import theta_from_centerline
from pipeline.observers import ExtendedKalmanFilter, LuenbergerObserver
from pipeline.prbm import Prbm, THESIS_INITIAL_STIFFNESS_Nm_per_rad
from pipeline.types import LinkFit

DEFAULT_GRAVITY_WORLD = np.array([0.0, 0.0, -9.81])  # world +z is up (DESIGN.md)


class Estimator(Protocol):
    name: str

    def step(self, v, fit: LinkFit | None) -> np.ndarray | None:
        """Tip (3,) in world m for the frame ``v`` (a run's VisionOutput), or None."""


@dataclass
class _Delayed:
    """The commanded field ``delay_s`` back in time: the acting field lags the command (§3.4.1).

    Time-based, so a compliance identified at one frame rate serves a recording at another:
    linear interpolation between the frames around ``t - delay_s``. Before the recording has
    run for ``delay_s`` the acting field is unknown: None, and the estimators make no estimate
    (guessing it, e.g. holding the first frame's, leaves the observers a start-up error that
    their small process noise takes long to forget).
    """

    delay_s: float
    t_ns: list = field(default_factory=list)
    B: list = field(default_factory=list)

    def __call__(self, t_ns: int, B: np.ndarray) -> np.ndarray | None:
        B = np.asarray(B, dtype=np.float64)
        self.t_ns.append(int(t_ns))
        self.B.append(B)
        if self.delay_s <= 0:
            return B
        target = int(t_ns) - round(self.delay_s * 1e9)
        k = bisect.bisect_right(self.t_ns, target) - 1
        if k < 0:
            return None
        if self.t_ns[k] == target or k + 1 >= len(self.t_ns):
            return self.B[k]
        w = (target - self.t_ns[k]) / (self.t_ns[k + 1] - self.t_ns[k])
        return (1.0 - w) * self.B[k] + w * self.B[k + 1]


class PrbmEstimator:
    """A PRBM solved per frame from the (delayed) field, warm-started from the previous frame."""

    def __init__(self, name: str, model: Prbm, gravity_world, T_world_base, delay_s: float = 0.0):
        self.name, self.model = name, model
        self.g, self.T = gravity_world, T_world_base
        self.field = _Delayed(delay_s)
        self.prev = None
        self.last = None

    def step(self, v, fit):
        B = self.field(v.t_ns, v.field_world_T)
        if B is None or not np.all(np.isfinite(B)):
            return None
        est = self.model.solve(
            B, self.g, self.T, warm_start=self.prev, gradient_force_world_N=v.gradient_force_world_N
        )
        self.prev, self.last = est, est
        return est.tip_world


class ObserverEstimator:
    """An observer (Luenberger or EKF) fed the delayed field and the vision angles if any.

    The vision angles are those of the observer's chain (n links of L/n, resampled from the
    fit's centerline by :func:`vision_chain_angles`), the measurement the observers expect.
    """

    def __init__(
        self,
        name: str,
        observer,
        catheter,
        T_world_base,
        delay_s: float = 0.0,
        degraded_inflation: float = 1.0,
        angles: ChainAngles | None = None,
    ):
        self.name, self.observer = name, observer
        self.catheter, self.T = catheter, T_world_base
        self.angles = angles or ChainAngles(catheter, T_world_base)
        self.field = _Delayed(delay_s)
        self.degraded_inflation = float(degraded_inflation)
        self.last = None

    def step(self, v, fit):
        B = self.field(v.t_ns, v.field_world_T)
        if B is None or not np.all(np.isfinite(B)):
            return None
        theta = None
        if fit is not None:
            n = self.observer.n_vision
            theta = self.angles([fit], n)[0]
        if isinstance(self.observer, ExtendedKalmanFilter):
            # The EKF also fuses the silhouettes' refined tip (None when refused); a degraded
            # frame's measurement counts for less (issue 13: the observers use the quality).
            tip = getattr(v, "tip_refined_world", None)
            scale = self.degraded_inflation if v.quality == "degraded" else 1.0
            self.last = self.observer.step(
                B, theta, v.gradient_force_world_N, tip_measured_world=tip, noise_scale=scale
            )
        else:
            self.last = self.observer.step(B, theta, v.gradient_force_world_N)
        return self.last.tip_world


def gravity_of(rec) -> np.ndarray:
    g = getattr(rec, "gravity_world", None)
    return DEFAULT_GRAVITY_WORLD if g is None else np.asarray(g, dtype=np.float64)


def vision_chain_angles(
    fits: Sequence[LinkFit | None], catheter, n: int, T_world_base
) -> np.ndarray:
    """Vision joint angles (F, n, 2) in the PRBM chain of n links of L/n; NaN where vision failed.

    The fitter's links need not be L/n long: its dense centerline is resampled into the chain
    (pipeline.kinematics.theta_from_centerline), so identification sees the PRBM's geometry.
    """
    theta = np.full((len(fits), n, 2), np.nan)
    ell = catheter.length_m / n
    for f, fit in enumerate(fits):
        if fit is None:
            continue
        c = getattr(fit, "centerline_world", None)
        try:
            theta[f] = (
                theta_from_centerline(c, n, T_world_base, ell) if c is not None else fit.theta
            )
        except ValueError:
            if fit.theta.shape == (n, 2):
                theta[f] = fit.theta
    return theta


class ChainAngles:
    """:func:`vision_chain_angles` of one catheter and base pose, each fit's angles computed
    once per chain length and kept while the fit lives (``id`` keys hold the fit too).

    Why: pass 2 takes the same angles of every frame five times (both identifications, the
    EKF's noise estimate, both observers), ~1 ms each in Python: ~5 s of a 1640-frame run.
    Each fit's angles are :func:`vision_chain_angles` of that fit alone, as in the loop there,
    so they are the same numbers.
    """

    def __init__(self, catheter, T_world_base) -> None:
        self.catheter, self.T = catheter, T_world_base
        self._memo: dict[tuple[int, int], tuple[LinkFit, np.ndarray]] = {}

    def __call__(self, fits: Sequence[LinkFit | None], n: int) -> np.ndarray:
        theta = np.full((len(fits), n, 2), np.nan)
        for f, fit in enumerate(fits):
            if fit is None:
                continue
            hit = self._memo.get((id(fit), n))
            if hit is None or hit[0] is not fit:
                hit = (fit, vision_chain_angles([fit], self.catheter, n, self.T)[0])
                self._memo[(id(fit), n)] = hit
            theta[f] = hit[1]
        return theta


def smoothed_fits(vision: Sequence, config: Config, T_world_base) -> list[LinkFit | None]:
    """The fits the estimators and the identification take: each ``ok`` frame's fit, averaged
    over ``[fitting] moving_average`` frames (causal or centred); None where vision failed."""
    fits = [v.fit if v.status == "ok" else None for v in vision]
    f = config.fitting
    if f.moving_average <= 1:
        return fits
    # A filter over the sequence of fits (it lives with the fitter, but runs here, in pass 2).
    from pipeline.fitting import JointMovingAverage

    return JointMovingAverage(f.moving_average, f.moving_average_mode, T_world_base).filter(fits)


def identify_from_vision(
    rec,
    vision: Sequence,
    fits: Sequence[LinkFit | None],
    config: Config,
    cubic: bool,
    *,
    n_links: int | None = None,
    delay: int | str = "auto",
    max_delay: int | None = None,
    bootstrap: int | None = None,
    method: str | None = None,
    angles: ChainAngles | None = None,
) -> ComplianceModel:
    """Thesis eq. 2.35 (2.36 with ``cubic``) on a recording's vision angles and commanded fields.

    What a run identifies (``fits``: :func:`smoothed_fits`) and what ``cathtrack identify``
    writes. Frames without vision are left out of the fit; the delay between field and shape
    is estimated by cross-correlation (``delay="auto"``) and compensated (thesis §3.4.1).
    ``n_links``, ``max_delay``, ``bootstrap``, ``method``: None takes the config's.
    ``angles``: a pass's :class:`ChainAngles` (the same numbers, computed once).
    """
    n = n_links if n_links is not None else config.fitting.n_links
    if not isinstance(n, int) or n < 1:
        raise ValueError(
            f"identification needs a fixed number of links ([fitting] n_links or --links), got {n!r}"
        )
    # a suspect frame (pipeline/quality.py: its shape contradicts what we know) takes no part,
    # as the EKF rejects it: its angles are the fitter's failure, not the catheter's response
    fits = [None if v.quality == "suspect" else f for v, f in zip(vision, fits, strict=True)]
    n_ok = sum(f is not None for f in fits)
    if n_ok < config.prbm.identify_min_frames:
        raise ValueError(
            f"too few frames: {n_ok} with vision, identification needs "
            f"{config.prbm.identify_min_frames} ([prbm] identify_min_frames)"
        )
    angles = angles or ChainAngles(rec.catheter, rec.T_world_base)
    theta = angles(fits, n)
    B = np.stack([np.asarray(v.field_world_T, dtype=np.float64) for v in vision])
    grad = None
    if any(v.gradient_force_world_N is not None for v in vision):
        grad = np.stack(
            [
                np.zeros(3) if v.gradient_force_world_N is None else v.gradient_force_world_N
                for v in vision
            ]
        )
    return identify_from_angles(
        rec,
        theta,
        B,
        grad,
        config,
        cubic,
        delay=delay,
        max_delay=max_delay,
        bootstrap=bootstrap,
        method=method,
    )


def identify_from_angles(
    rec,
    theta: np.ndarray,
    fields_world_T: np.ndarray,
    gradient_forces_world_N: np.ndarray | None,
    config: Config,
    cubic: bool,
    *,
    delay: int | str = "auto",
    max_delay: int | None = None,
    bootstrap: int | None = None,
    method: str | None = None,
) -> ComplianceModel:
    """The identification of the PRBM chain of ``theta``'s (F, n, 2) links of L/n on the
    recording's catheter, gravity and base pose (:func:`pipeline.compliance.identify`), with the
    config's search and the recording's frame rate (which turns the delay into seconds).

    ``max_delay`` (default ``[prbm] max_delay_frames``) is capped at a third of the frames,
    so that the delay search keeps most of a short recording's pairs.
    """
    p = config.prbm
    n = int(np.asarray(theta).shape[1])
    chain = Prbm.from_catheter(rec.catheter, n, placement="start")  # the vision chain
    longest = p.max_delay_frames if max_delay is None else int(max_delay)
    model = identify(
        chain,
        theta,
        fields_world_T,
        gravity_of(rec),
        rec.T_world_base,
        gradient_forces_world_N,
        cubic=cubic,
        delay=delay,
        max_delay=min(longest, max(1, len(theta) // 3)),
        bootstrap=p.bootstrap if bootstrap is None else int(bootstrap),
        method=p.identify_method if method is None else method,
    )
    # The delay is counted in this recording's frames: keep its rate to turn it into seconds.
    return replace(model, meta={**model.meta, "frame_rate_hz": float(rec.frame_rate_hz)})


def delay_s(compliance: ComplianceModel, rec) -> float:
    """The identified field delay in seconds (frames at the identification's frame rate)."""
    rate = float(compliance.meta.get("frame_rate_hz", rec.frame_rate_hz))
    return float(compliance.delay_frames) / rate


def _against_model(rec, vision, fits, model: Prbm, delay: int, angles: ChainAngles | None = None):
    """The vision chain's angles (F, n, 2) and the identified model's angles and tips on the
    delayed fields: what the data-driven noises compare."""
    angles = angles or ChainAngles(rec.catheter, rec.T_world_base)
    theta = angles(fits, model.n_links)
    B = np.stack([np.asarray(v.field_world_T, dtype=np.float64) for v in vision])
    F = len(B)
    # the field acting `delay` frames later (the first frames take the first field); a delay
    # longer than the recording leaves only those
    Bd = np.concatenate([np.repeat(B[:1], min(delay, F), axis=0), B[: max(F - delay, 0)]])
    # frames without a field (NaN) have no prediction: they drop out of the noise estimates
    pred_theta = np.full((F, model.n_links, 2), np.nan)
    pred_tip = np.full((F, 3), np.nan)
    known = np.all(np.isfinite(Bd), axis=1)
    if known.any():
        th, tip, _ = model.solve_sequence(Bd[known], gravity_of(rec), rec.T_world_base)
        pred_theta[known], pred_tip[known] = th, tip
    return theta, pred_theta, pred_tip


def _white_scatter(residual: np.ndarray) -> float:
    """The frame-to-frame scatter of a residual (nan if none): the model error varies slowly,
    the noise does not; differencing removes the first, /sqrt(2) undoes the doubling of the
    second."""
    r = np.diff(residual, axis=0)
    return float(np.nanstd(r) / np.sqrt(2.0)) if np.isfinite(r).any() else float("nan")


def vision_noise_rad(rec, vision, fits, model: Prbm, delay: int, against=None) -> float:
    """The vision angles' noise (rad), from the data: :func:`_white_scatter` of their residual
    against the identified model (floor 1e-4 rad; 0.01 without vision). ``against``: the
    :func:`_against_model` of these arguments, if already computed."""
    theta, pred_theta, _ = against or _against_model(rec, vision, fits, model, delay)
    noise = _white_scatter(theta - pred_theta)
    return 0.01 if not np.isfinite(noise) else max(noise, 1e-4)


def tip_noise_m(rec, vision, fits, model: Prbm, delay: int, against=None) -> tuple[float, float]:
    """The EKF's two tip-related noises (m), from the data.

    * the refined tip's noise per axis: :func:`_white_scatter` of its residual against the
      identified model's tip, as :func:`vision_noise_rad` does for the angles (floor 2 um);
    * the chain's kinematic mismatch: the RMS per axis of the model's tip at the vision angles
      minus the refined tip. The observers' chain has links of L/n while the body bends
      continuously, so even exact angles put the chain's tip off the body's by this much;
      the EKF adds it to the angles' noise (spread over the length) so that the angle and tip
      measurements do not pull against each other.

    Returns (nan, nan) when the recording has no refined tips.
    """
    tips = np.array(
        [
            np.full(3, np.nan)
            if getattr(v, "tip_refined_world", None) is None
            else np.asarray(v.tip_refined_world, dtype=np.float64)
            for v in vision
        ]
    )
    if not np.isfinite(tips).any():
        return float("nan"), float("nan")
    theta, _, pred_tip = against or _against_model(rec, vision, fits, model, delay)
    noise = _white_scatter(tips - pred_tip)
    noise = 1e-4 if not np.isfinite(noise) else max(noise, 2e-6)
    mismatch = [
        model.tip_pose(th, rec.T_world_base)[:3, 3] - tip
        for th, tip in zip(theta, tips, strict=True)
        if np.all(np.isfinite(th)) and np.all(np.isfinite(tip))
    ]
    kin = float(np.sqrt(np.mean(np.square(mismatch)))) if mismatch else 0.0
    return noise, kin


def _identified_models(rec, vision, fits, config: Config, want_cubic: bool, angles=None):
    """(linear ComplianceModel, its Prbm, cubic Prbm or None): from a file or from vision."""
    p, cat = config.prbm, rec.catheter
    if p.compliance_file:
        linear = ComplianceModel.load(p.compliance_file)
        cubic = linear if linear.model == "cubic" else None
    elif not want_cubic:
        linear = identify_from_vision(rec, vision, fits, config, cubic=False, angles=angles)
        cubic = None
    else:
        linear, cubic = _identify_both(rec, vision, fits, config, angles)
    n = linear.n_links
    model = Prbm.from_catheter(cat, n, placement="start", compliance=linear)
    cubic_model = None
    if cubic is not None:
        cubic_model = Prbm.from_catheter(cat, n, placement="start", compliance=cubic)
    return linear, model, cubic, cubic_model


def _identify_both(rec, vision, fits, config: Config, angles=None):
    """(linear, cubic) :class:`ComplianceModel`: the two identifications side by side, the
    cubic one on a second thread.

    Why: they are independent and most of their time is the PRBM's compiled sequence
    solver (``nogil``), so the second core halves pass 2's longest step. Each is the same
    computation as alone (its own chain, no shared state, seeded bootstrap), so the models are
    bit-identical; the linear one's error comes first, as when they ran one after the other.
    """
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(1, thread_name_prefix="cathtrack-identify")
    try:
        angles = angles or ChainAngles(rec.catheter, rec.T_world_base)
        angles(fits, config.fitting.n_links)  # once, before the threads share them
        kw = {"angles": angles}
        cubic = pool.submit(identify_from_vision, rec, vision, fits, config, cubic=True, **kw)
        linear = identify_from_vision(rec, vision, fits, config, cubic=False, **kw)
        return linear, cubic.result()
    finally:
        # an interrupt or the linear fit's error does not wait for the cubic fit to end
        pool.shutdown(wait=False, cancel_futures=True)


def box_edge_note(model) -> str | None:
    """The line a run says when the output-error fit left joint axes on its box (two decades
    from the prior, compliance.refine_output_error): their stiffness is the box's, not the
    data's (an axis the recording hardly moves). None when there are none."""
    axes = (model.meta or {}).get("output_error_at_box_edge") or []
    if not axes:
        return None
    return (
        f"identification: {', '.join(axes)} not identified by these data (the stiffness ended "
        "on its bound, 100x from the physics prior); the identified models use the bound there"
    )


def build_estimators(
    rec, vision: Sequence, fits: Sequence[LinkFit | None], config: Config, log=None, info=None
) -> list:
    """The estimators of a run, in frame order from here on.

    Identification (when any identified estimator is wanted) comes first: its field delay is
    a property of the coils, so ``prbm_physics`` uses it too. If it fails (too few frames, an
    ill-posed fit, a non-physical stiffness) the identified estimators are left out with a log
    line and the others run without delay compensation.
    """
    g, T, cat = gravity_of(rec), rec.T_world_base, rec.catheter
    p, o = config.prbm, config.observers
    wanted = set(p.estimators)
    angles = ChainAngles(cat, T)  # the vision angles, computed once for all of the pass
    ident = None
    if wanted & {"prbm_identified", "prbm_cubic", "luenberger", "ekf"}:
        try:
            ident = _identified_models(rec, vision, fits, config, "prbm_cubic" in wanted, angles)
        except ValueError as e:
            if log is not None:
                log(f"identified estimators skipped: {e}")
    note = None if ident is None else box_edge_note(ident[0])
    if note is not None and log is not None:
        log(note)
    d_s = 0.0 if ident is None else delay_s(ident[0], rec)
    if ident is not None and info is not None:
        info["identification"] = ident[0]
    out: list = []
    if "prbm_initial" in wanted:  # ModelG: the thesis' initial stiffness, no delay shift
        initial = Prbm.from_catheter(
            cat, 3, placement="start", compliance=THESIS_INITIAL_STIFFNESS_Nm_per_rad
        )
        out.append(PrbmEstimator("prbm_initial", initial, g, T))
    if "prbm_physics" in wanted:
        physics = Prbm.from_catheter(cat, p.n_links, placement=p.placement)
        out.append(PrbmEstimator("prbm_physics", physics, g, T, delay_s=d_s))
    if ident is None:
        return out
    _linear, model, cubic, cubic_model = ident
    if "prbm_identified" in wanted:
        out.append(PrbmEstimator("prbm_identified", model, g, T, delay_s=d_s))
    if "prbm_cubic" in wanted and cubic_model is not None:
        out.append(PrbmEstimator("prbm_cubic", cubic_model, g, T, delay_s=delay_s(cubic, rec)))
    # Each estimator its own copy of the identified model: the model's solver writes into its
    # own scratch arrays, and pass 2 steps the estimators on threads (pipeline/run.py).
    if "luenberger" in wanted:
        obs = LuenbergerObserver(copy.deepcopy(model), g, T, gain=o.luenberger_gain)
        out.append(ObserverEstimator("luenberger", obs, cat, T, delay_s=d_s, angles=angles))
    if "ekf" in wanted:
        delay_frames = round(d_s * rec.frame_rate_hz)
        sigma = o.ekf_measurement_std_rad
        tip_std = o.ekf_tip_std_m
        if sigma is None or tip_std is None:
            against = _against_model(rec, vision, fits, model, delay_frames, angles)
            noise_tip, kin_m = tip_noise_m(rec, vision, fits, model, delay_frames, against)
            if sigma is None:
                sigma = vision_noise_rad(rec, vision, fits, model, delay_frames, against)
                if np.isfinite(kin_m):
                    # the chain's mismatch, as angle noise: the chain's tip moves ~0.6 L per
                    # radian of all its joints, so 3 kin / L covers the mismatch at the tip
                    # at ~2 sigma, where the chi-square gate would otherwise refuse the frame
                    sigma = float(np.hypot(sigma, 3.0 * kin_m / cat.length_m))
            if tip_std is None:
                # the frame-to-frame scatter bounds the noise from above (it also holds the
                # change of the model's error between frames, large in a sparse recording):
                # capped at 0.1 mm, past any tip the refinement accepts (0.6 px ~ 0.04 mm)
                tip_std = min(noise_tip, 1e-4) if np.isfinite(noise_tip) else 1e-4
        if info is not None:
            info["ekf_measurement_std_rad"] = sigma
            info["ekf_tip_std_m"] = tip_std
        ekf = ExtendedKalmanFilter(
            copy.deepcopy(model),
            g,
            T,
            process_std_rad=o.ekf_process_std_rad,
            measurement_std_rad=sigma,
            estimate_compliance=o.ekf_estimate_compliance,
            tip_std_m=tip_std,
        )
        out.append(
            ObserverEstimator(
                "ekf",
                ekf,
                cat,
                T,
                delay_s=d_s,
                degraded_inflation=config.quality.degraded_inflation,
                angles=angles,
            )
        )
    return out
