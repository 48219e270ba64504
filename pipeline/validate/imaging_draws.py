"""Calibration error drawn afresh for every frame (issue 13, items 5 and 6).

Part of :mod:`pipeline.validate.imaging`. A recording holds one rig, so its calibration-error
condition tracks all its frames with one perturbed rig: the error the rig causes is then
nearly the same in every frame (0.27 mm, against the outline's ~0.006 mm), and the share of
frames whose error lies in the tip covariance's 95 % ellipsoid is 0 or 100 % with one draw
of chance, whatever the covariance. A coverage means something only over many draws, so here
frame i of the same images (rendered through the true rig, ``truth/rig_true.yaml``) is
tracked by a chain built with its own rig: the true rig perturbed by a draw from the
covariance that the recording's rig file states (``Camera.sigma_*``, diagonal, as
:func:`pipeline.uncertainty.calibration_covariance` reads it: what the tracker is told),
seeded per frame. Each draw has its own perfect-method bound (the true tip projected through
the true rig, triangulated with that draw's rig). The chain is the run's vision chain
(:class:`pipeline.vision.VisionChain`, default config) on one frame, without a warm start.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from calibration import Rig


def draw_rig(true_rig: Rig, stated_rig: Rig, rng: np.random.Generator) -> Rig:
    """The true rig perturbed by one draw per camera from the covariance the stated rig's
    calibration sigmas give (``[dfx, dfy, dcx, dcy (px), w (3, rad), dt (3, m)]``, camera
    frame: ``X' = R(w) X + dt``), carrying those sigmas (what its rig file would say)."""
    from pipeline.simulate.imaging import CalibrationError
    from pipeline.uncertainty import calibration_covariance

    cams = {}
    for n, true in true_rig.cameras.items():
        stated = stated_rig.cameras[n]
        Sigma = calibration_covariance(stated)
        if Sigma is None:
            raise ValueError(f"draw_rig: the rig's camera {n!r} states no calibration sigmas")
        p = rng.multivariate_normal(np.zeros(10), Sigma)
        # CalibrationError's focal parameters are relative
        p[0] /= true.K[0, 0]
        p[1] /= true.K[1, 1]
        cam = CalibrationError.perturb_camera(true, p)
        cams[n] = replace(
            cam,
            sigma_f_px=stated.sigma_f_px,
            sigma_c_px=stated.sigma_c_px,
            sigma_rot_rad=stated.sigma_rot_rad,
            sigma_t_m=stated.sigma_t_m,
        )
    prov = dict(true_rig.provenance)
    prov["perturbed"] = "one draw from the stated calibration covariance"
    return Rig(cams, prov)


def _row(out, truth_tip_world: np.ndarray | None) -> dict:
    """A results.csv-like ``vision`` row (the keys :func:`frame_metrics` reads)."""
    row = {"frame": str(out.index), "estimator": "vision", "status": out.status}
    row["reason"] = out.reason
    row["quality"] = getattr(out, "quality", "") or ""
    if out.status != "ok" or truth_tip_world is None:
        return row
    tip = np.asarray(out.fit.tip_world, np.float64)
    d = (tip - np.asarray(truth_tip_world, np.float64)) * 1e3
    row.update({f"tip_{a}_m": repr(float(v)) for a, v in zip("xyz", tip, strict=True)})
    row.update({f"err_{a}_mm": repr(float(v)) for a, v in zip("xyz", d, strict=True)})
    row["err_mm"] = repr(float(np.linalg.norm(d)))
    C = out.tip_cov_world_m2
    if C is not None:
        C = np.asarray(C, np.float64)
        for k, (i, j) in zip(("xx", "xy", "xz", "yy", "yz", "zz"), _PAIRS, strict=True):
            row[f"tip_cov_{k}_m2"] = repr(float(C[i, j]))
    return row


_PAIRS = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


def calibration_draws(recording: Path, config, seed: int = 0) -> dict | None:
    """Every frame tracked with its own rig drawn from the stated calibration covariance
    (module docstring): ``{"rows": [...], "bound_mm": [...], "ours_mm": [...],
    "draws": F}``, or None for a recording without a true rig that differs from its own or
    whose rig states no calibration sigmas."""
    from pipeline.recording import open_recording
    from pipeline.segmentation.background import BackgroundModel
    from pipeline.simulate.imaging_render import true_rig_of
    from pipeline.uncertainty import NuisancePool
    from pipeline.validate.imaging import perfect_method_tips
    from pipeline.vision import VisionChain, pooled_tip_covariance

    true_rig = true_rig_of(recording)
    if true_rig is None:
        return None
    rec = open_recording(recording)
    stated = rec.rig
    if not all(stated.cameras[n].has_calibration_sigma for n in stated.names):
        return None
    bg = BackgroundModel.from_recording(rec, config.segmentation)
    rows, bound_mm, ours_mm = [], [], []  # bound and ours per tracked frame (nan: dropped)
    pool = NuisancePool()  # the covariance's nuisance terms pooled in frame order, as a run
    for frame in rec:
        # one draw per frame, its own seed (the frame's index and the protocol's seed)
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 13, 5, int(frame.index)]))
        rig_i = draw_rig(true_rig, stated, rng)
        # the tube priors follow the rig the chain is told
        chain = VisionChain.from_config(
            config,
            rig_i,
            rec.catheter,
            rec.T_world_base,
            BackgroundModel(bg.backgrounds, bg.notes),
            cameras=rec.cameras,
        )
        out = pooled_tip_covariance(pool, chain.process(frame))
        truth = None if frame.truth is None else np.asarray(frame.truth.tip_world, np.float64)
        rows.append(_row(out, truth))
        if truth is None:
            continue
        b = perfect_method_tips(true_rig, rig_i, truth[None])[0]
        bound_mm.append(float(np.linalg.norm(b - truth) * 1e3))
        tip = np.asarray(out.fit.tip_world) if out.status == "ok" else np.full(3, np.nan)
        ours_mm.append(float(np.linalg.norm(tip - truth) * 1e3))
    return {"rows": rows, "bound_mm": bound_mm, "ours_mm": ours_mm, "draws": len(rows),
            "quality": [r["quality"] if r["status"] == "ok" else "dropped" for r in rows]}  # fmt: skip


def draws_summary(draws: dict) -> dict:
    """Coverage, NEES and the bound ratio over the per-frame draws."""
    from pipeline.validate.imaging import frame_metrics

    m = frame_metrics(draws["rows"])
    b = np.asarray(draws["bound_mm"], np.float64)
    o = np.asarray(draws["ours_mm"], np.float64)
    q = np.asarray(draws["quality"])
    tracked = np.isfinite(o)
    good = tracked & (q == "ok")

    def rms(x):
        return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")

    bound_rms, ours_rms = rms(b[tracked]), rms(o[tracked])
    # the frames reported ok: what a user is told to trust, against the same frames' bound
    bound_ok, ours_ok = rms(b[good]), rms(o[good])
    return {
        "flagged_fraction": m["flagged_fraction"],
        "ours_rms_ok_mm": ours_ok,
        "bound_rms_ok_mm": bound_ok,
        "ratio_to_bound_ok": ours_ok / bound_ok if bound_ok > 0 else float("nan"),
        "draws": int(draws["draws"]),
        "tracked": m["tracked"],
        "coverage_95": m["coverage_95"],
        "coverage_95_interval": m.get("coverage_95_interval"),
        "nees_mean": m["nees_mean"],
        "nees_frames": m["nees_frames"],
        "tip_rms_mm": m.get("tip_rms_mm"),
        "tip_max_mm": m.get("tip_max_mm"),
        "silent_over_0.5mm": m["silent_over_0.5mm"],
        "bound_rms_mm": bound_rms,
        "bound_max_mm": float(np.max(b)) if b.size else float("nan"),
        "ours_rms_mm": ours_rms,
        "ratio_to_bound": ours_rms / bound_rms if bound_rms > 0 else float("nan"),
    }


__all__ = ["calibration_draws", "draw_rig", "draws_summary"]
