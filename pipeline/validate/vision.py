"""`cathtrack validate vision`: the thesis' protocols A1-A3 and B2-B3 on simulated recordings.

Each protocol renders its scenario (cached in ``OUT/scenarios/<name>``), runs the vision stages
on every frame exactly as the run loop composes them (segmentation -> C++ carving -> Open3D
filtering -> link fitting -> tip and centerline refinement from the silhouettes, plus the
ultrasound sweep for B3) and compares with the truth the simulator wrote. The thesis worked on
point clouds exported from CAD (A1, A2) or from its stereo system (A3); here every number comes
from rendered images through the whole chain. A2's noise protocol adds the thesis' uniform
noise (appendix .2.5) to those carved clouds (for the cloud fitter alone, and through the whole
chain) and, as the image-side analogue, to the silhouettes' outline.

Writes ``OUT/results.json`` (the keys of issue 5, percent and mm) and ``OUT/report.md`` with
the thesis' numbers beside ours, plots, and a note wherever a target is missed.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

from pipeline.config import Config, FittingConfig
from pipeline.filtering import phantom_fraction
from pipeline.fitting import fit_circle, menger_curvature
from pipeline.io import atomic_write_text
from pipeline.recording import open_recording
from pipeline.types import Cloud
from pipeline.ultrasound import sweep
from pipeline.vision import VisionChain, VisionTrace

# (scenario, frames, every): small subsets of the thesis' protocols
SCENARIOS = {
    "constant-curvature": (3, 1),
    "bend-sweep": (180, 10),
    "two-curvature": (3, 1),
    "rotation": (200, 10),
    "helix": (80, 1),
}

THESIS = {
    "A1_radius_global_err_pct": 0.1,
    "A1_radius_triple_max_err_pct": 10.04,
    "A2_radius_err_mean_pct": 1.2,
    "A2_radius_err_std_pct": 0.86,
    "A2_noise_joint_shift_mm_10": 0.07,
    "A2_noise_joint_shift_mm_50": 0.2,
    "A2_noise_joint_shift_mm_90": 0.38,
    "A2_noise_joint_shift_chain_mm_10": 0.07,
    "A2_noise_joint_shift_chain_mm_50": 0.2,
    "A2_noise_joint_shift_chain_mm_90": 0.38,
    "A3_curv1_err_per_m": -7.27,
    "A3_curv2_err_per_m": -10.21,
    "B2_x_err_pct": 1.35,
    "B2_d_err_pct": 1.72,
    "B2_alpha_err_deg": 0.97,
    "B3_radius_err_stereo_pct": 2.39,
    "B3_radius_err_ultrasound_pct": 22.81,
    "tip_err_rms_mm": float("nan"),
    "tip_err_max_mm": float("nan"),
}
TARGETS = {  # key: (limit, how)
    "A1_radius_global_err_pct": (0.5, "abs"),
    "A2_radius_err_mean_pct": (0.5, "abs"),
    "A2_noise_joint_shift_mm_10": (0.035, "abs"),
    "A2_noise_joint_shift_mm_50": (0.1, "abs"),
    "A2_noise_joint_shift_mm_90": (0.19, "abs"),
    "A2_noise_joint_shift_chain_mm_10": (0.035, "abs"),
    "A2_noise_joint_shift_chain_mm_50": (0.1, "abs"),
    "A2_noise_joint_shift_chain_mm_90": (0.19, "abs"),
    "A3_curv1_err_per_m": (3.0, "abs"),
    "A3_curv2_err_per_m": (3.0, "abs"),
    "B2_x_err_pct": (0.5, "abs"),
    "B2_d_err_pct": (0.5, "abs"),
    "B2_alpha_err_deg": (0.3, "abs"),
    "B3_radius_err_stereo_pct": (1.0, "abs"),
    "B3_radius_err_ultrasound_pct": (5.0, "abs"),
    "tip_err_rms_mm": (0.3, "abs"),
}


def _scenario(out: Path, name: str, progress: bool) -> Path:
    from pipeline.simulate.scenarios import simulate

    path = out / "scenarios" / name
    if not (path / "recording.yaml").is_file():
        frames, every = SCENARIOS[name]
        # in-process rendering: forking a pool after OpenCV/Open3D started threads can hang
        simulate(
            name, path, frames=frames, every=every, progress=progress, overwrite=True, workers=1
        )
    return path


class _Protocol:
    """One scenario's recording and the vision chain of ``cathtrack run`` on it
    (pipeline/vision.py), with the per-stage times of every frame it processed."""

    def __init__(self, path: Path, config: Config, fitting: FittingConfig | None = None):
        self.rec = open_recording(path)
        self.cfg = config if fitting is None else config.model_copy(update={"fitting": fitting})
        self.chain = VisionChain.from_recording(self.rec, self.cfg)
        self.times: dict[str, list[float]] = {}

    def frames(self):
        for fr in self.rec:
            if fr.status == "ok":
                yield fr

    def trace(self, fr) -> VisionTrace:
        """The frame through the chain; raises ValueError with the reason it was dropped."""
        out, trace = self.chain.trace(fr)
        if trace is None:
            raise ValueError(out.reason)
        for k, v in out.timings_s.items():
            self.times.setdefault(k, []).append(v)
        return trace


def _tip_margin_m(trace: VisionTrace) -> float:
    """How much of the body before the magnet :func:`body_curvature` leaves out: the carved
    fit extrapolates the last 7.5 mm (the magnet's phantom reaches over it); the refined
    centerline measures it up to where the magnet hides it, then joins the magnet."""
    refined = trace.refinement is not None and trace.refinement.centerline is not None
    return 0.5e-3 if refined else 7.5e-3


def _final_fit(trace: VisionTrace):
    return trace.fit if trace.refinement is None else trace.refinement.fit


def _arc_position(C: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])


def body_curvature(fit, cat, margin_m: float = 1.5e-3, tip_margin_m: float = 7.5e-3) -> float:
    """Curvature (1/m) of the fitted centerline over the flexible body (the magnet is straight).

    The last ``tip_margin_m`` before the magnet is left out: there the fitter continues the
    body by extrapolation, because the magnet's two-view phantom reaches over it.
    """
    C = fit.centerline_world
    s = _arc_position(C)
    sel = (s >= margin_m) & (s <= s[-1] - cat.magnet_length_m - tip_margin_m)
    if sel.sum() < 3:
        return float("nan")
    _, _, r, _ = fit_circle(C[sel])
    return 0.0 if not np.isfinite(r) else 1.0 / r


def _radius(points) -> float:
    if len(points) < 3:
        return float("nan")
    return fit_circle(points)[2]


def body_joints(fit, cat) -> np.ndarray:
    J = fit.joints_world
    s = _arc_position(J)
    return J[s <= s[-1] - cat.magnet_length_m + 1e-9]


def _pct(est, ref):
    return 100.0 * (est - ref) / ref


def _wrap_deg(a):
    return (np.degrees(a) + 180.0) % 360.0 - 180.0


def _outline_noise(mask: np.ndarray, a_px: float, rng) -> np.ndarray:
    """The mask with its outline moved by uniform noise of +-``a_px`` px, independently per
    pixel: the signed distance to the outline plus U(-a, a), thresholded at zero."""
    m = np.asarray(mask, dtype=np.uint8)
    inside = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    outside = cv2.distanceTransform(1 - m, cv2.DIST_L2, 5)
    sdf = np.where(m > 0, inside - 0.5, 0.5 - outside)  # px, positive inside
    return sdf + rng.uniform(-a_px, a_px, sdf.shape) > 0


def _noise_protocols(ch: _Protocol, clouds: list) -> dict:
    """Thesis .2.5: uniform noise of 10, 50 and 90 % of the body radius, the mean shift of the
    joints against the noise-free result (mm). Three readings:

    * ``A2_noise_joint_shift_mm_*``: the thesis' protocol, on x and y of the carved cloud, for
      the cloud fitter alone (what the thesis measured on its CAD clouds);
    * ``A2_noise_joint_shift_chain_mm_*``: the same noisy clouds through the whole chain (fit,
      then the silhouette refinement of ``cathtrack run``; the silhouettes are unchanged);
    * ``A2_outline_noise_joint_shift_mm_*``: the same amplitudes on the silhouettes' outline
      instead (each outline pixel moved independently by U(-a, a), a in pixels at the body's
      depth), through carving, filtering, fitting and refinement.
    """
    cat = ch.rec.catheter
    rng = np.random.default_rng(0)
    out = {}

    def shift(f, ref):
        return np.linalg.norm(f.joints_world - ref.joints_world, axis=1).mean()

    for frac in (10, 50, 90):
        a = frac / 100 * cat.body_radius_m
        cloud_s, chain_s, outline_s = [], [], []
        for filt, f_cloud, sil, f_chain in clouds:
            P = filt.points_world.copy()
            P[:, :2] += rng.uniform(-a, a, (len(P), 2))  # thesis .2.5: uniform, on x and y
            noisy = Cloud(P, filt.voxel_m)
            try:
                f_noisy = ch.chain.fit(noisy)
                cloud_s.append(shift(f_noisy, f_cloud))
                chain_s.append(shift(ch.chain.refine(f_noisy, sil.masks).fit, f_chain))
            except ValueError:
                cloud_s.append(float("nan"))
                chain_s.append(float("nan"))
            masks = {}
            for name, m in sil.masks.items():
                cam = ch.rec.rig.cameras[name]
                z = float(np.median(cam.to_camera(f_chain.centerline_world)[:, 2]))
                a_px = a * 0.5 * (cam.K[0, 0] + cam.K[1, 1]) / z
                masks[name] = _outline_noise(m, a_px, rng)
            try:
                f = ch.chain.fit(ch.chain.filter(ch.chain.carve(masks)))
                outline_s.append(shift(ch.chain.refine(f, masks).fit, f_chain))
            except ValueError:
                outline_s.append(float("nan"))
        out[f"A2_noise_joint_shift_mm_{frac}"] = float(1e3 * np.nanmean(cloud_s))
        out[f"A2_noise_joint_shift_chain_mm_{frac}"] = float(1e3 * np.nanmean(chain_s))
        out[f"A2_outline_noise_joint_shift_mm_{frac}"] = float(1e3 * np.nanmean(outline_s))
    return out


def run_protocols(out: Path, config: Config, progress: bool = True) -> tuple[dict, dict]:
    res: dict = {}
    series: dict = {}
    timing: dict[str, list[float]] = {}
    phantom = {"carved": [], "filtered": []}
    iou = []

    def chain(name, **fitting):
        fc = config.fitting.model_copy(update=fitting) if fitting else None
        return _Protocol(_scenario(out, name, progress), config, fc)

    def account(ch, trace, fr):
        sil, carved, filt = trace.silhouettes, trace.carved, trace.filtered
        cat = ch.rec.catheter
        C = fr.truth.centerline_world
        tol = config.carving.voxel_m * 0.87
        args = (C, cat.body_radius_m, cat.magnet_radius_m, cat.magnet_length_m, tol)
        phantom["carved"].append(phantom_fraction(carved.points_world, *args))
        phantom["filtered"].append(phantom_fraction(filt.points_world, *args))
        if fr.truth.masks:
            for cam, m in sil.masks.items():
                t = np.asarray(fr.truth.masks[cam], bool)
                iou.append(float((m & t).sum() / max((m | t).sum(), 1)))

    # ---- A1: 60 deg constant curvature, 7 links (8 origins as Tab. 3.1)
    ch = chain("constant-curvature", n_links=7)
    cat = ch.rec.catheter
    k_true = math.radians(60.0) / cat.body_length_m
    a1_glob, a1_tri, a1_cent, noise_clouds = [], [], [], []
    for fr in ch.frames():
        try:
            tr = ch.trace(fr)
            account(ch, tr, fr)
            f = _final_fit(tr)
        except ValueError as e:
            series.setdefault("dropped", []).append(f"A1 frame {fr.index}: {e}")
            continue
        Jb = body_joints(f, cat)
        r = _radius(Jb)
        a1_glob.append(_pct(r, 1 / k_true))
        kt = menger_curvature(Jb[:-2], Jb[1:-1], Jb[2:])
        a1_tri.append(np.max(np.abs(_pct(1 / kt, 1 / k_true))) if kt.size else float("nan"))
        a1_cent.append(_pct(1 / body_curvature(f, cat, tip_margin_m=_tip_margin_m(tr)), 1 / k_true))
        # the noise protocol perturbs the cloud alone: its reference is the cloud's own fit
        noise_clouds.append((tr.filtered, tr.fit, tr.silhouettes, f))
    res["A1_radius_global_err_pct"] = float(np.nanmean(np.abs(a1_glob)))
    res["A1_radius_triple_max_err_pct"] = float(np.nanmax(a1_tri))
    res["A1_radius_centerline_err_pct"] = float(np.nanmean(np.abs(a1_cent)))
    for k, v in ch.times.items():
        timing.setdefault(k, []).extend(v)

    ch_a1 = ch
    # ---- A2: bend sweep 1..180 deg (every 10th frame) and the noise protocol on A1's clouds
    ch = chain("bend-sweep")
    bends, errs, errs_joint = [], [], []
    for fr in ch.frames():
        try:
            tr = ch.trace(fr)
            account(ch, tr, fr)
            f = _final_fit(tr)
        except ValueError as e:
            series.setdefault("dropped", []).append(f"A2 frame {fr.index}: {e}")
            continue
        C = fr.truth.centerline_world
        sC = _arc_position(C)
        _, _, r_true, _ = fit_circle(C[sC <= cat.body_length_m])
        bends.append(math.degrees(cat.body_length_m / r_true))
        errs.append(_pct(1 / body_curvature(f, cat, tip_margin_m=_tip_margin_m(tr)), r_true))
        rj = _radius(body_joints(f, cat))
        errs_joint.append(_pct(rj, r_true))
    bends, errs = np.array(bends), np.array(errs)
    res["A2_radius_err_mean_pct"] = float(np.nanmean(np.abs(errs)))
    res["A2_radius_err_std_pct"] = float(np.nanstd(np.abs(errs)))
    thesis_range = (bends >= 10) & (bends <= 60)
    res["A2_radius_err_mean_pct_10_60deg"] = (
        float(np.mean(np.abs(errs[thesis_range]))) if thesis_range.any() else float("nan")
    )
    res["A2_radius_err_mean_pct_joints"] = float(np.nanmean(np.abs(errs_joint)))
    series["A2"] = {
        "bend_deg": bends.tolist(),
        "err_pct": errs.tolist(),
        "err_joints_pct": list(map(float, errs_joint)),
    }
    res.update(_noise_protocols(ch_a1, noise_clouds))
    for k, v in ch.times.items():
        timing.setdefault(k, []).extend(v)

    # ---- A3: the printed two-curvature rod, 19 links, breaks found automatically
    ch = chain("two-curvature", n_links=19)
    k1, k2, nbreaks, profile = [], [], [], None
    for fr in ch.frames():
        try:
            f = _final_fit(ch.trace(fr))
        except ValueError as e:
            series.setdefault("dropped", []).append(f"A3 frame {fr.index}: {e}")
            continue
        ks = np.asarray(f.segment_curvature_per_m)
        nbreaks.append(int(f.break_s_m.size))
        k1.append(float(ks[np.argmin(np.abs(ks - 100.0))] - 100.0))
        k2.append(float(ks[np.argmin(np.abs(ks - 200.0))] - 200.0))
        profile = {"breaks_mm": (1e3 * f.break_s_m).tolist(), "curv": ks.tolist()}
    res["A3_curv1_err_per_m"] = float(np.mean(k1))
    res["A3_curv2_err_per_m"] = float(np.mean(k2))
    res["A3_breaks_found"] = float(np.mean(nbreaks))
    series["A3"] = profile

    # ---- B2 / B3: rotating 60 deg bend; tip parameters; radius from stereo and ultrasound
    ch = chain("rotation")
    truth = ch.rec.truth_arrays()
    fidx = {int(n): i for i, n in enumerate(ch.rec.frame_numbers)}
    ex, ed, ea, rs, ru, ru_mean = [], [], [], [], [], []
    b2 = {"x": [], "d": [], "alpha": [], "x_true": [], "d_true": [], "alpha_true": []}
    us_cfg = config.ultrasound
    fit_us = ch.cfg.fitting.model_copy(update=dict(march_step_m=0.005, magnet_length_m=0.0))
    for fr in ch.frames():
        try:
            tr = ch.trace(fr)
            account(ch, tr, fr)
            f, filt = _final_fit(tr), tr.filtered
        except ValueError as e:
            series.setdefault("dropped", []).append(f"B frame {fr.index}: {e}")
            continue
        i = fidx[int(fr.index)] if int(fr.index) in fidx else fr.index
        x_t, d_t, a_t = (float(truth[k][i]) for k in ("tip_x_m", "tip_d_m", "tip_alpha_rad"))
        ex.append(_pct(f.tip_x_m, x_t))
        ed.append(_pct(f.tip_d_m, d_t))
        ea.append(_wrap_deg(f.tip_alpha_rad - a_t))
        for key, val in (("x", f.tip_x_m), ("d", f.tip_d_m), ("alpha", f.tip_alpha_rad)):
            b2[key].append(float(val))
        b2["x_true"].append(x_t)
        b2["d_true"].append(d_t)
        b2["alpha_true"].append(a_t)
        r_true = cat.body_length_m / math.radians(60.0)
        rs.append(_pct(1 / body_curvature(f, cat, tip_margin_m=_tip_margin_m(tr)), r_true))
        for mode, dest in (("circle", ru), ("mean", ru_mean)):
            sw = sweep(filt, us_cfg.model_copy(update=dict(centre_fit=mode)), t0_ns=fr.t_ns)
            try:
                fu = ch.chain.fit_sections(sw.centres, fit_us)
                C = fu.centerline_world
                s = _arc_position(C)
                sel = (s >= 1.5e-3) & (s <= s[-1] - cat.magnet_length_m - 1.5e-3)
                dest.append(_pct(_radius(C[sel]), r_true))
            except ValueError:
                dest.append(float("nan"))
    res["B2_x_err_pct"] = float(np.mean(np.abs(ex)))
    res["B2_d_err_pct"] = float(np.mean(np.abs(ed)))
    res["B2_alpha_err_deg"] = float(np.sqrt(np.mean(np.square(ea))))
    res["B2_alpha_err_mean_deg"] = float(np.mean(ea))
    res["B3_radius_err_stereo_pct"] = float(np.nanmean(np.abs(rs)))
    res["B3_radius_err_ultrasound_pct"] = float(np.nanmean(np.abs(ru)))
    res["B3_radius_err_ultrasound_thesis_mean_pct"] = float(np.nanmean(np.abs(ru_mean)))
    series["B2"] = b2
    series["B3"] = {
        "stereo_pct": list(map(float, rs)),
        "us_pct": list(map(float, ru)),
        "us_mean_pct": list(map(float, ru_mean)),
    }

    # ---- vision tip on the helix recording (physics-driven)
    ch = chain("helix")
    errs_tip, dropped = [], 0
    for fr in ch.frames():
        try:
            f = _final_fit(ch.trace(fr))
        except ValueError:
            dropped += 1
            continue
        errs_tip.append(np.linalg.norm(f.tip_world - fr.truth.tip_world))
    e = 1e3 * np.array(errs_tip)
    res["tip_err_rms_mm"] = float(np.sqrt(np.mean(e * e))) if e.size else float("nan")
    res["tip_err_max_mm"] = float(e.max()) if e.size else float("nan")
    res["tip_err_mean_mm"] = float(e.mean()) if e.size else float("nan")
    res["helix_frames_dropped"] = dropped
    series["helix_tip_err_mm"] = e.tolist()
    for k, v in ch.times.items():
        timing.setdefault(k, []).extend(v)

    res["segmentation_iou_min"] = float(np.min(iou)) if iou else float("nan")
    res["segmentation_iou_mean"] = float(np.mean(iou)) if iou else float("nan")
    res["phantom_carved_pct"] = float(100 * np.mean(phantom["carved"]))
    res["phantom_filtered_pct"] = float(100 * np.mean(phantom["filtered"]))
    res["frames_dropped"] = len(series.get("dropped", []))
    res["stage_median_ms"] = {k: float(1e3 * np.median(v)) for k, v in timing.items() if v}
    return res, series


def _plots(out: Path, series: dict) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    a2 = series.get("A2")
    if a2:
        fig, ax = plt.subplots(figsize=(6, 3.2))
        ax.plot(a2["bend_deg"], a2["err_pct"], "o-", label="centerline circle (ours)")
        ax.plot(a2["bend_deg"], a2["err_joints_pct"], "s--", label="circle through joints")
        ax.axhspan(-0.5, 0.5, color="g", alpha=0.15, label="target ±0.5%")
        ax.set_xlabel("bend (deg)")
        ax.set_ylabel("radius error (%)")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "a2_radius.png", dpi=110)
        plt.close(fig)
        names.append("a2_radius.png")
    b2 = series.get("B2")
    if b2:
        fig, axs = plt.subplots(1, 3, figsize=(10, 3))
        for ax, key, scale, unit in zip(
            axs, ("x", "d", "alpha"), (1e3, 1e3, 180 / math.pi), ("mm", "mm", "deg"), strict=True
        ):
            ax.plot(np.array(b2[f"{key}_true"]) * scale, "k-", label="truth")
            ax.plot(
                np.array(b2[key]) * scale if key != "alpha" else np.degrees(np.unwrap(b2[key])),
                "r.",
                label="fit",
            )
            if key == "alpha":
                axs[2].lines[0].set_ydata(np.degrees(np.unwrap(b2["alpha_true"])))
            ax.set_title(f"{key} ({unit})")
        axs[0].legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "b2_tip_parameters.png", dpi=110)
        plt.close(fig)
        names.append("b2_tip_parameters.png")
    e = series.get("helix_tip_err_mm")
    if e:
        fig, ax = plt.subplots(figsize=(6, 3))
        ax.plot(e, ".-")
        ax.set_xlabel("frame")
        ax.set_ylabel("vision tip error (mm)")
        fig.tight_layout()
        fig.savefig(out / "helix_tip_error.png", dpi=110)
        plt.close(fig)
        names.append("helix_tip_error.png")
    return names


_NOISE_WHY = (
    "the thesis' protocol on the cloud fitter alone, without the silhouettes: the carved cloud's "
    "0.5 mm voxels alias along the body and the noise dithers that pattern; the largest shifts "
    "are the magnet's two joints (its axis is the body's continuation, pipeline/fitting/magnet.py) "
    "and the base joint (the first millimetre's points, pipeline/fitting/march.py). The chain's "
    "joints come from the silhouettes, which the cloud's noise does not reach "
    "(A2_noise_joint_shift_chain_mm_*)"
)
WHY = {
    "A1_radius_global_err_pct": "the joints' circle; the refined centerline's own circle is "
    "listed as A1_radius_centerline_err_pct",
    "A2_radius_err_mean_pct": "the mean over 1-180 deg includes the 1 deg bend, whose body "
    "sagitta is 0.1 mm",
    "A2_noise_joint_shift_mm_10": _NOISE_WHY,
    "A2_noise_joint_shift_mm_50": _NOISE_WHY,
    "A2_noise_joint_shift_mm_90": _NOISE_WHY,
    "A2_noise_joint_shift_chain_mm_90": "the base joint: its place along the body comes from "
    "the noisy cloud's end",
    "A3_curv1_err_per_m": "the break detector's smoothing half-width near the breaks",
    "A3_curv2_err_per_m": "the break detector's smoothing half-width near the breaks",
    "B3_radius_err_stereo_pct": "the refined centerline's circle over the body",
    "B3_radius_err_ultrasound_pct": "the sweep slices the voxelised, tube-trimmed cloud, so each "
    "section holds a few voxels and near the bend's end the cuts are oblique",
    "tip_err_rms_mm": "frames where the magnet's pose could not be fitted to the silhouettes "
    "keep the carved tip (see the dropped reasons)",
}


def report_markdown(res: dict, plots: list[str]) -> str:
    lines = [
        "# Vision validation (thesis protocols A1-A3, B2-B3)",
        "",
        "Rendered scenarios -> segmentation -> C++ carving -> Open3D filtering -> link fitter "
        "-> tip and centerline refinement from the silhouettes (and the ultrasound sweep for "
        "B3), compared with the simulator's truth. The thesis' numbers are from CAD point "
        "clouds (A1, A2, B2, B3) or its stereo system (A3). A2's noise keys: `_mm_*` the "
        "thesis' cloud noise for the cloud fitter alone, `_chain_mm_*` the same noisy clouds "
        "through the whole chain, `A2_outline_noise_*` the same amplitudes on the silhouettes' "
        "outline (each outline pixel moved independently).",
        "",
        "| key | ours | thesis | target | met |",
        "| --- | ---: | ---: | ---: | :---: |",
    ]
    missed = []
    for key in THESIS:
        v = res.get(key, float("nan"))
        lim = TARGETS.get(key)
        ok = "" if lim is None else ("yes" if abs(v) <= lim[0] else "**no**")
        if ok == "**no**":
            missed.append(key)
        t = THESIS[key]
        lines.append(
            f"| {key} | {v:.3f} | {'' if not np.isfinite(t) else f'{t:g}'} | "
            f"{'' if lim is None else f'<= {lim[0]:g}'} | {ok} |"
        )
    lines += ["", "Further measurements:", ""]
    for key, v in res.items():
        if key in THESIS or isinstance(v, (dict, list)):
            continue
        lines.append(f"- {key}: {v:.4g}" if isinstance(v, float) else f"- {key}: {v}")
    lines.append(
        f"- stage median times (ms): {json.dumps({k: round(v, 2) for k, v in res.get('stage_median_ms', {}).items()})}"
    )
    if missed:
        lines += ["", "## Targets missed and why", ""]
        for key in missed:
            lines.append(
                f"- **{key}** = {res[key]:.3f} (target {TARGETS[key][0]:g}): {WHY.get(key, 'see the numbers above')}."
            )
    lines += [""] + [f"![{p}]({p})" for p in plots]
    return "\n".join(lines) + "\n"


def validate_vision(out, config: Config | None = None, *, progress: bool = True) -> dict:
    """Run the protocols; write ``out/results.json`` and ``out/report.md`` (atomically)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res, series = run_protocols(out, config or Config(), progress=progress)
    plots = _plots(out, series)
    atomic_write_text(out / "results.json", json.dumps(res, indent=2, default=float))
    atomic_write_text(out / "series.json", json.dumps(series, default=float))
    atomic_write_text(out / "report.md", report_markdown(res, plots))
    return res
