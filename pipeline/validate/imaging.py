"""`cathtrack validate imaging`: the vision chain under realistic imaging (issue 13, item 1).

For each named condition (:data:`CONDITIONS`, built from :mod:`pipeline.simulate.imaging`) the
same moving catheter (:func:`~pipeline.simulate.imaging_render.imaging_sequence`: a bend sweep
whose plane turns, 40 frames by default; the shapes are computed once) is rendered into
``OUT/recordings/<condition>`` (cached: re-rendered only when the condition, frames or seed
change) and run through :func:`pipeline.run.run_recording`, the real chain with the default
config (nothing tuned per condition; the run folder's MCAP and HTML report are not written),
into ``OUT/runs/<condition>``. From each run's results.csv (estimator ``vision``):

* tip error against the truth: mean, median, RMS, p99 and max (mm) over the tracked frames;
* frames dropped (and dropped among the frames where the catheter is fully in view, from the
  recording's ``visible_fraction``), frames flagged (a ``quality`` column other than ``ok``,
  if results.csv has one; until then "no flags yet");
* silent errors: frames reported ``ok`` (and not flagged) whose tip is more than 0.5 mm, and
  more than 1 mm, from the truth;
* uncertainty: the 95 % coverage (NEES <= chi2_3(0.95) = 7.815) and the mean NEES, from
  ``tip_cov_{xx,xy,xz,yy,yz,zz}_m2`` or ``tip_std_{x,y,z}_{m,mm}`` columns if present, else n/a;
* under calibration error, the bound a perfect method reaches (issue 13, item 6): the true tip
  projected through the true rig (``truth/rig_true.yaml``, where the images came from) and
  triangulated with the nominal rig (the recording's, perturbed), and our error against it;
  and, since one rig for every frame makes the coverage 0 or 100 % by one draw's chance, the
  coverage, NEES and bound over a rig drawn for every frame from the covariance the rig file
  states (:mod:`pipeline.validate.imaging_draws`): the condition's coverage.

Writes ``OUT/results.json`` and ``OUT/report.md`` (atomically) and returns the results.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import time
from pathlib import Path

import numpy as np

from pipeline.io import atomic_write_text
from pipeline.simulate import imaging as im
from pipeline.uncertainty import binomial_interval

CHI2_3_95 = 7.814727903251178  # 95 % quantile of chi-square with 3 degrees of freedom

# name -> (conditions, one-line description). Every noisy condition uses the BigMag cameras'
# sensor (EmvaCamera defaults: IMX174) at 8 bit; "noise-*" name the noise on the backdrop.
CONDITIONS: dict[str, tuple[tuple, str]] = {
    "clean": ((), "ideal sensor (no noise), optics blur 0.9 px"),
    "noise-1dn": ((im.EmvaCamera(),), "IMX174 at 0 dB: ~1.2 DN on the backdrop"),
    "noise-4dn": ((im.EmvaCamera(gain_db=24),), "24 dB: ~4.6 DN"),
    "noise-9dn": ((im.EmvaCamera(gain_db=36),), "36 dB (K = 0.5 DN/e-): ~9 DN"),
    "noise-9dn-light": (
        (im.EmvaCamera(gain_db=36), im.Illumination()),
        "~9 DN, vignetting 30 % and a 30 % lamp gradient",
    ),
    "noise-9dn-snapshot": (
        (im.EmvaCamera(gain_db=36), im.Illumination(), im.NoisyBackground(1)),
        "~9 DN, non-uniform light, and background images that are one noisy snapshot",
    ),
    "12bit": ((im.EmvaCamera(gain_db=24, bits=12),), "24 dB, 12-bit stored as 16-bit"),
    "bayer": (
        (im.EmvaCamera(gain_db=12, bayer="RGGB"),),
        "colour sensor (RGGB) at 12 dB, debayered by OpenCV",
    ),
    "shadow": ((im.EmvaCamera(), im.Shadow()), "the catheter's soft shadow from each lamp"),
    "jpeg80-flicker": (
        (im.EmvaCamera(), im.Jpeg(80), im.Flicker(0.03)),
        "JPEG q80 and +-3 % flicker per frame",
    ),
    "light-catheter": (
        (im.EmvaCamera(), im.LightMaterial()),
        "opaque light catheter: body ~140, magnet ~120 DN",
    ),
    "low-contrast": (
        (im.EmvaCamera(gain_db=24), im.LowContrast(cnr=2.0, magnet_cnr=3.0)),
        "translucent catheter at CNR 2 (magnet 3), ~4.6 DN noise",
    ),
    "motion-blur": ((im.EmvaCamera(), im.MotionBlur()), "20 ms exposure, 8 sub-frame renders"),
    "sheath": ((im.EmvaCamera(), im.Sheath()), "an inserter sheath hides the first 5 mm"),
    "coil-edge": (
        (im.EmvaCamera(), im.CoilEdge()),
        "a coil hides the side view above ~22 mm (the magnet, late)",
    ),
    "tool": ((im.EmvaCamera(), im.Tool()), "a 2 mm tool crosses the top view"),
    "calibration-error": (
        (im.EmvaCamera(), im.CalibrationError()),
        "tracked with a rig drawn from a calibration's covariance",
    ),
    "other-rig": ((im.EmvaCamera(), im.OtherRig()), "1280x1024, fx 3000, oblique views"),
    "no-background": (
        (im.EmvaCamera(), im.NoBackground()),
        "the recording has no background images",
    ),
}
# issue 13's targets: RMS <= 0.05 mm and max <= 0.25 mm under these conditions
ACCURACY_TARGET = {
    "conditions": (
        "clean", "noise-1dn", "noise-4dn", "noise-9dn", "noise-9dn-light", "noise-9dn-snapshot",
        "12bit", "bayer",
        "shadow", "jpeg80-flicker", "light-catheter", "low-contrast", "other-rig",
        "no-background",
    ),
    "rms_mm": 0.05,
    "max_mm": 0.25,
}  # fmt: skip
CALIBRATION_RATIO_TARGET = 1.5
DROPPED_TARGET = 0.02  # fraction, frames where the catheter is fully in view
COVERAGE_TARGET = (0.90, 0.98)


def _key(name: str, conditions, frames: int, seed: int) -> str:
    blob = json.dumps([name, im.describe(conditions), frames, seed], sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def render_condition(out: Path, name: str, sequence, seed: int) -> Path:
    """The condition's recording in ``out/recordings/<name>`` (rendered unless cached)."""
    from pipeline.simulate.imaging_render import write_imaging_recording

    conditions = CONDITIONS[name][0]
    path = out / "recordings" / name
    key = _key(name, conditions, len(sequence.scene), seed)
    stamp = path / "truth" / "imaging_key.txt"
    if (path / "recording.yaml").is_file() and stamp.is_file() and stamp.read_text() == key:
        return path
    write_imaging_recording(path, sequence, conditions, seed=seed, overwrite=True, name=name)
    atomic_write_text(stamp, key)
    return path


# ----------------------------------------------------------------------------------------------
# reading a run


def _float(s: str) -> float:
    try:
        return float(s)
    except (TypeError, ValueError):
        return float("nan")


def read_vision_rows(results_csv: Path) -> list[dict]:
    """The ``vision`` estimator's rows of a run's results.csv, one per frame in frame order.

    A frame without one (a run in which vision never tracked has no ``vision`` column at
    all) counts as dropped, with the reason its other rows give."""
    with open(results_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    by_frame: dict[int, dict] = {}
    for r in rows:
        k = int(r["frame"])
        if r.get("estimator") == "vision":
            by_frame[k] = r
        elif k not in by_frame or by_frame[k].get("estimator") != "vision":
            by_frame.setdefault(k, {"frame": r["frame"], "estimator": "vision",
                                    "status": "dropped", "reason": r.get("reason", "")})  # fmt: skip
    return [by_frame[k] for k in sorted(by_frame)]


def _covariance(row: dict) -> np.ndarray | None:
    """The tip's covariance (3 x 3, m^2) from a results.csv row, if it carries one."""
    keys = ("xx", "xy", "xz", "yy", "yz", "zz")
    if all(f"tip_cov_{k}_m2" in row for k in keys):
        v = [_float(row[f"tip_cov_{k}_m2"]) for k in keys]
        C = np.array([[v[0], v[1], v[2]], [v[1], v[3], v[4]], [v[2], v[4], v[5]]])
        return C if np.all(np.isfinite(C)) else None
    for unit, scale in (("m", 1.0), ("mm", 1e-3)):
        names = [f"tip_std_{a}_{unit}" for a in "xyz"]
        if all(n in row for n in names):
            s = np.array([_float(row[n]) for n in names]) * scale
            return np.diag(s * s) if np.all(np.isfinite(s)) and np.all(s > 0) else None
    return None


def frame_metrics(rows: list[dict], visible: np.ndarray | None = None) -> dict:
    """Per-condition figures of the ``vision`` rows (module docstring). ``visible`` (F, C):
    the catheter's visible fraction per frame and camera (1 = fully in view)."""
    n = len(rows)
    has_quality = bool(rows) and "quality" in rows[0]
    ok = np.array([r["status"] == "ok" for r in rows], bool)
    flagged = np.array([has_quality and r.get("quality", "") not in ("", "ok") for r in rows], bool)
    err = np.array([_float(r.get("err_mm", "")) for r in rows])
    d = np.array([[_float(r.get(f"err_{a}_mm", "")) for a in "xyz"] for r in rows]).reshape(-1, 3)
    in_view = np.ones(n, bool) if visible is None else np.all(np.asarray(visible) >= 1.0, axis=1)
    e = err[ok & np.isfinite(err)]
    reported_ok = ok & ~flagged & np.isfinite(err)
    res = {
        "frames": n,
        "tracked": int(ok.sum()),
        "dropped_fraction": float((~ok).sum() / n) if n else float("nan"),
        "frames_in_view": int(in_view.sum()),
        "dropped_in_view_fraction": (
            float((~ok & in_view).sum() / in_view.sum()) if in_view.any() else float("nan")
        ),
        "flags": "quality column" if has_quality else "no flags yet",
        "flagged_fraction": float(flagged.sum() / n) if n else float("nan"),
        "silent_over_0.5mm": int((reported_ok & (err > 0.5)).sum()),
        "silent_over_1mm": int((reported_ok & (err > 1.0)).sum()),
    }
    if e.size:
        res.update(
            {
                "tip_mean_mm": float(e.mean()),
                "tip_median_mm": float(np.median(e)),
                "tip_rms_mm": float(np.sqrt(np.mean(e * e))),
                "tip_p99_mm": float(np.percentile(e, 99)),
                "tip_max_mm": float(e.max()),
                "tip_bias_mm": np.nanmean(d[ok], axis=0).tolist(),
            }
        )
    else:
        res.update({k: float("nan") for k in ("tip_mean_mm", "tip_median_mm", "tip_rms_mm")})
        res.update({"tip_p99_mm": float("nan"), "tip_max_mm": float("nan")})
    nees = []
    for r, good, dd in zip(rows, ok, d, strict=True):
        C = _covariance(r) if good else None
        if C is not None and np.all(np.isfinite(dd)):
            try:
                x = dd * 1e-3
                nees.append(float(x @ np.linalg.solve(C, x)))
            except np.linalg.LinAlgError:
                continue
    if nees:
        nees_a = np.array(nees)
        res["coverage_95"] = float(np.mean(nees_a <= CHI2_3_95))
        res["coverage_95_interval"] = binomial_interval(int(np.sum(nees_a <= CHI2_3_95)), len(nees))
        res["nees_mean"] = float(nees_a.mean())
        res["nees_frames"] = len(nees)
    else:
        res["coverage_95"] = None
        res["nees_mean"] = None
        res["nees_frames"] = 0
    return res


# ----------------------------------------------------------------------------------------------
# the perfect method under calibration error


def triangulate(cameras, uv: dict[str, np.ndarray], x0: np.ndarray, iterations: int = 8):
    """The world point (3,) whose projections through ``cameras`` best fit the pixels ``uv``
    (camera name -> (2,)) in least squares (Gauss-Newton from ``x0``, numerical Jacobian)."""
    x = np.asarray(x0, np.float64).copy()
    names = list(uv)

    def residual(p):
        return np.concatenate([cameras[n].project(p[None])[0] - uv[n] for n in names])

    for _ in range(iterations):
        r = residual(x)
        J = np.empty((r.size, 3))
        for k in range(3):
            h = np.zeros(3)
            h[k] = 1e-7
            J[:, k] = (residual(x + h) - r) / 1e-7
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        x += step
        if np.linalg.norm(step) < 1e-12:
            break
    return x


def perfect_method_tips(true_rig, nominal_rig, tips_true_world: np.ndarray) -> np.ndarray:
    """Issue 13 item 6: each true tip projected through the true rig (where the images came
    from) and triangulated with the nominal rig (the one tracked with): (F, 3) world, m."""
    out = np.empty_like(np.asarray(tips_true_world, np.float64))
    for i, X in enumerate(np.asarray(tips_true_world, np.float64)):
        uv = {n: true_rig.cameras[n].project(X[None])[0] for n in nominal_rig.names}
        out[i] = triangulate(nominal_rig.cameras, uv, X)
    return out


def calibration_bound(recording: Path, rows: list[dict]) -> dict | None:
    """Bound of a perfect method and our error against it, for a recording with a true rig
    different from its own (None otherwise)."""
    from calibration import Rig
    from pipeline.recording import open_recording
    from pipeline.simulate.imaging_render import true_rig_of

    true_rig = true_rig_of(recording)
    if true_rig is None:
        return None
    rec = open_recording(recording)
    nominal = rec.rig
    if all(
        np.allclose(true_rig.cameras[n].K, nominal.cameras[n].K)
        and np.allclose(true_rig.cameras[n].T_cam_world, nominal.cameras[n].T_cam_world)
        for n in nominal.names
    ):
        return None
    assert isinstance(nominal, Rig)
    truth = rec.truth_arrays()
    tips = np.asarray(truth["tip"], np.float64)
    frames = [int(f) for f in truth["frame"]] if "frame" in truth else list(range(len(tips)))
    bound = perfect_method_tips(true_rig, nominal, tips)
    e_bound = np.linalg.norm(bound - tips, axis=1) * 1e3
    by_frame = {f: i for i, f in enumerate(frames)}
    ours, ours_vs_bound = [], []
    for r in rows:
        i = by_frame.get(int(r["frame"]))
        if r["status"] != "ok" or i is None:
            continue
        tip = np.array([_float(r[f"tip_{a}_m"]) for a in "xyz"])
        ours.append(np.linalg.norm(tip - tips[i]) * 1e3)
        ours_vs_bound.append(np.linalg.norm(tip - bound[i]) * 1e3)
    rms = float(np.sqrt(np.mean(e_bound**2)))
    ours_rms = float(np.sqrt(np.mean(np.square(ours)))) if ours else float("nan")
    return {
        "bound_rms_mm": rms,
        "bound_max_mm": float(e_bound.max()),
        "ours_rms_mm": ours_rms,
        "ratio_to_bound": ours_rms / rms if rms > 0 else float("nan"),
        "ours_vs_bound_rms_mm": (
            float(np.sqrt(np.mean(np.square(ours_vs_bound)))) if ours else float("nan")
        ),
        "image_shift_px": _image_shift_px(true_rig, nominal, rec),
    }


def _image_shift_px(true_rig, nominal, rec) -> float:
    """RMS shift (px) of the truth centerline's image between the true and the nominal rig."""
    C = np.asarray(rec.truth_arrays()["centerline"], np.float64).reshape(-1, 3)
    d = [true_rig.cameras[n].project(C) - nominal.cameras[n].project(C) for n in nominal.names]
    return float(np.sqrt(np.mean(np.sum(np.concatenate(d) ** 2, axis=1))))


# ----------------------------------------------------------------------------------------------
# the protocol


def run_condition(out: Path, name: str, sequence, seed: int, config) -> dict:
    """Render (or reuse) one condition's recording, run it, and measure."""
    from pipeline.run import run_recording

    t0 = time.perf_counter()
    rec_path = render_condition(out, name, sequence, seed)
    t1 = time.perf_counter()
    run_dir = out / "runs" / name
    summary = run_recording(rec_path, run_dir, config, progress=False, overwrite=True)
    t2 = time.perf_counter()
    rows = read_vision_rows(run_dir / "results.csv")
    with np.load(rec_path / "truth.npz") as z:
        visible = z["visible_fraction"] if "visible_fraction" in z.files else None
    res = frame_metrics(rows, visible)
    res["description"] = CONDITIONS[name][1]
    res["conditions"] = im.describe(CONDITIONS[name][0])
    res["dropped_reasons"] = [d["reason"] for d in summary.get("dropped", [])][:5]
    res["refined"] = summary.get("refined")
    res["render_s"] = t1 - t0
    res["run_s"] = t2 - t1
    bound = calibration_bound(rec_path, rows)
    if bound is not None:
        res["calibration_bound"] = bound
    if im.first(CONDITIONS[name][0], im.CalibrationError) is not None:
        # one rig for every frame makes the coverage all-or-nothing: the coverage and the
        # bound over a draw per frame (pipeline/validate/imaging_draws.py)
        from pipeline.validate.imaging_draws import calibration_draws, draws_summary

        t3 = time.perf_counter()
        draws = calibration_draws(rec_path, config, seed)
        if draws is not None:
            res["calibration_draws"] = draws_summary(draws)
            res["calibration_draws"]["run_s"] = time.perf_counter() - t3
    res["errors_mm"] = [_float(r.get("err_mm", "")) for r in rows]
    return res


def targets_met(name: str, res: dict) -> dict[str, bool]:
    """Which of issue 13's targets this condition meets (only those that apply to it)."""
    met = {}
    if name in ACCURACY_TARGET["conditions"]:
        met["rms"] = bool(res["tip_rms_mm"] <= ACCURACY_TARGET["rms_mm"])
        met["max"] = bool(res["tip_max_mm"] <= ACCURACY_TARGET["max_mm"])
    b = res.get("calibration_bound")
    if b is not None:
        met["bound_ratio"] = bool(b["ratio_to_bound"] <= CALIBRATION_RATIO_TARGET)
    met["no_silent_0.5mm"] = res["silent_over_0.5mm"] == 0
    if res["frames_in_view"]:
        met["dropped_in_view"] = bool(res["dropped_in_view_fraction"] <= DROPPED_TARGET)
    cover = _coverage_of(res)["coverage_95"]
    if cover is not None:
        lo, hi = COVERAGE_TARGET
        met["coverage"] = bool(lo <= cover <= hi)
    return met


def _coverage_of(res: dict) -> dict:
    """Where the condition's coverage comes from: the per-frame calibration draws where it
    has them (one rig for all frames gives 0 or 100 %), else its run."""
    return res.get("calibration_draws") or res


def validate_imaging(
    out,
    *,
    frames: int = 40,
    conditions: list[str] | None = None,
    seed: int = 0,
    config=None,
    progress: bool = True,
) -> dict:
    """Run the protocol (module docstring); write ``out/results.json`` and ``out/report.md``."""
    from pipeline.config import Config
    from pipeline.simulate.imaging_render import imaging_sequence

    names = list(CONDITIONS) if not conditions else list(conditions)
    unknown = [n for n in names if n not in CONDITIONS]
    if unknown:
        raise ValueError(f"unknown imaging condition(s) {unknown}; known: {', '.join(CONDITIONS)}")
    if int(frames) < 1:
        raise ValueError(f"frames must be >= 1, got {frames}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = config or Config()
    # the run folder's MCAP and HTML report are outputs, not part of the chain
    cfg = cfg.model_copy(
        update={"report": False, "logging": cfg.logging.model_copy(update={"mcap": False})}
    )
    sequence = imaging_sequence(int(frames))  # the shapes, once for every condition
    results: dict = {}
    console = _console(progress)
    for name in names:
        try:
            res = run_condition(out, name, sequence, seed, cfg)
        except Exception as e:  # a crash under one condition is its result; the rest still run
            results[name] = {
                "crashed": f"{type(e).__name__}: {e}".strip(),
                "description": CONDITIONS[name][1],
                "conditions": im.describe(CONDITIONS[name][0]),
            }
            if console is not None:
                console.print(f"{name}: [bold red]crashed[/]: {results[name]['crashed']}")
            continue
        res["targets_met"] = targets_met(name, res)
        results[name] = res
        if console is not None:
            console.print(
                f"{name}: RMS {res['tip_rms_mm']:.3f} mm, max {res['tip_max_mm']:.3f} mm, "
                f"dropped {100 * res['dropped_fraction']:.0f} %, silent>0.5 "
                f"{res['silent_over_0.5mm']} (render {res['render_s']:.0f} s, run "
                f"{res['run_s']:.0f} s)"
            )
    doc = {
        "protocol": "cathtrack validate imaging (issue 13 item 1)",
        "frames": int(frames),
        "seed": int(seed),
        "sequence": sequence.scene.params,
        "targets": {
            "accuracy": ACCURACY_TARGET,
            "calibration_ratio": CALIBRATION_RATIO_TARGET,
            "dropped_in_view": DROPPED_TARGET,
            "coverage_95": COVERAGE_TARGET,
        },
        "conditions": results,
    }
    atomic_write_text(out / "results.json", json.dumps(doc, indent=2, default=_json) + "\n")
    atomic_write_text(out / "report.md", report_markdown(doc))
    if console is not None:
        console.print(rich_table(doc))
    return doc


def _json(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def _console(enabled: bool):
    if not enabled:
        return None
    import sys

    from rich.console import Console

    # the table is wide: a log file (no terminal) gets it unwrapped
    return Console() if sys.stdout.isatty() else Console(width=170)


def _fmt(v, digits=3) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float) and not math.isfinite(v):
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


COLUMNS = (
    "condition", "tracked", "dropped %", "flagged %", "mean", "RMS", "p99", "max",
    "silent >0.5", "silent >1", "cover95", "NEES", "targets",
)  # fmt: skip


def _row(name: str, r: dict) -> list[str]:
    if "crashed" in r:
        return [name] + ["-"] * (len(COLUMNS) - 2) + [f"crashed: {r['crashed'][:80]}"]
    met = r.get("targets_met", {})
    missed = [k for k, v in met.items() if not v]
    return [
        name,
        f"{r['tracked']}/{r['frames']}",
        f"{100 * r['dropped_fraction']:.0f}",
        "-" if r["flags"] == "no flags yet" else f"{100 * r['flagged_fraction']:.0f}",
        _fmt(r["tip_mean_mm"]),
        _fmt(r["tip_rms_mm"]),
        _fmt(r["tip_p99_mm"]),
        _fmt(r["tip_max_mm"]),
        str(r["silent_over_0.5mm"]),
        str(r["silent_over_1mm"]),
        "n/a" if _coverage_of(r)["coverage_95"] is None else _coverage_cell(_coverage_of(r)),
        _fmt(_coverage_of(r)["nees_mean"], 2),
        "met" if not missed else "missed: " + ", ".join(missed),
    ]


def _coverage_cell(r: dict) -> str:
    """The coverage with its 95 % interval (Clopper-Pearson), where the results carry one."""
    iv = r.get("coverage_95_interval")
    cell = f"{100 * r['coverage_95']:.0f} %"
    return cell if iv is None else cell + f" ({100 * iv[0]:.0f}-{100 * iv[1]:.0f})"


def coverage_target_chance(frames: int) -> float:
    """The probability that an exactly honest covariance meets the coverage target over
    ``frames`` independent frames: each frame inside its 95 % ellipsoid with probability
    0.95, the count binomial. Frames of one smooth sequence are correlated, which spreads the
    count further, so this is the most the target can be expected to hold."""
    from scipy.stats import binom

    lo, hi = COVERAGE_TARGET
    n = int(frames)
    k_lo, k_hi = math.ceil(lo * n - 1e-9), math.floor(hi * n + 1e-9)
    if k_hi < k_lo:
        return 0.0
    return float(binom.cdf(k_hi, n, 0.95) - binom.cdf(k_lo - 1, n, 0.95))


def same_errors(conds: dict, tol_mm: float = 1e-3) -> list[list[str]]:
    """Groups (2 or more) of conditions whose tip errors agree frame by frame within
    ``tol_mm`` (e.g. a sensor noise too small to move a mask's edge): one trial of the
    coverage between them, not several."""
    errs = {n: np.asarray(r["errors_mm"], float) for n, r in conds.items() if r.get("errors_mm")}
    groups: list[list[str]] = []
    for n, e in errs.items():
        for g in groups:
            f = errs[g[0]]
            if f.shape == e.shape and np.all(np.isfinite(e) == np.isfinite(f)):
                ok = np.isfinite(e)
                if np.all(np.abs(e[ok] - f[ok]) <= tol_mm):
                    g.append(n)
                    break
        else:
            groups.append([n])
    return [g for g in groups if len(g) > 1]


def _coverage_chance(doc: dict) -> str:
    frames = doc["frames"]
    p = coverage_target_chance(frames)
    text = (
        f"An honest covariance meets it over {frames} independent frames with probability "
        f"{100 * p:.0f} % (binomial; in {100 * 0.95**frames:.0f} % of such conditions all "
        "frames are inside)."
    )
    groups = same_errors(doc["conditions"])
    if groups:
        text += (
            " Conditions whose tip errors agree frame by frame within 1 um pass or fail "
            "together (one trial): " + "; ".join(", ".join(g) for g in groups) + "."
        )
    return text


def _draws_lines(draws: dict) -> list[str]:
    lines = [
        "",
        "### A rig drawn for every frame",
        "",
        "One rig for all frames gives an error that hardly changes from frame to frame, so its "
        "coverage is 0 or 100 % by one draw's chance. Here each frame is tracked by the "
        "vision chain (no warm start) with its own rig, the true one perturbed by a draw from "
        "the covariance its rig file states; coverage, NEES (in the table above) and the "
        "bound over these draws. ok: the frames reported `ok` against their own bound.",
        "",
        "| condition | draws | tracked | flagged % | silent >0.5 | cover95 | NEES | bound RMS "
        "| ours RMS | ours / bound | bound RMS (ok) | ours RMS (ok) | ours / bound (ok) |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: |",
    ]
    for n, d in draws.items():
        cover = "n/a" if d["coverage_95"] is None else _coverage_cell(d)
        lines.append(
            f"| {n} | {d['draws']} | {d['tracked']} | {100 * d['flagged_fraction']:.0f} | "
            f"{d['silent_over_0.5mm']} | {cover} | {_fmt(d['nees_mean'], 2)} | "
            f"{d['bound_rms_mm']:.3f} | {d['ours_rms_mm']:.3f} | {d['ratio_to_bound']:.2f} | "
            f"{d['bound_rms_ok_mm']:.3f} | {d['ours_rms_ok_mm']:.3f} | "
            f"{d['ratio_to_bound_ok']:.2f} |"
        )
    return lines


def rich_table(doc: dict):
    from rich.table import Table

    t = Table(title=f"vision tip under imaging conditions (mm, {doc['frames']} frames each)")
    for c in COLUMNS:
        t.add_column(c, justify="left" if c in ("condition", "targets") else "right")
    for name, r in doc["conditions"].items():
        t.add_row(*_row(name, r))
    return t


def report_markdown(doc: dict) -> str:
    conds = doc["conditions"]
    flags = {r["flags"] for r in conds.values() if "flags" in r}
    lines = [
        "# Vision under realistic imaging (issue 13)",
        "",
        f"Each condition: the same moving catheter ({doc['frames']} frames of a bend sweep from "
        "20 to 120 deg whose plane turns from 20 to 50 deg, seed "
        f"{doc['seed']}), rendered under the condition and run through `run_recording` with "
        "the default config; errors of the `vision` tip against the truth, in mm. "
        "Silent errors: frames reported `ok` (and not flagged) farther than 0.5 / 1 mm from "
        "the truth. " + ("Flags: no flags yet (results.csv has no `quality` column). " if flags == {"no flags yet"} else "")
        + "Coverage: share of frames whose error lies in the 95 % ellipsoid of the tip's "
        "covariance, with its 95 % Clopper-Pearson interval in brackets (the frames of one "
        "smooth sequence are not independent: the least the sampling error can be; n/a: "
        "results.csv carries no tip covariance or standard deviation yet).",
        "",
        "| " + " | ".join(COLUMNS) + " |",
        "| " + " | ".join("---" if c in ("condition", "targets") else "---:" for c in COLUMNS) + " |",
    ]  # fmt: skip
    for name, r in conds.items():
        lines.append("| " + " | ".join(_row(name, r)) + " |")
    bounds = {n: r["calibration_bound"] for n, r in conds.items() if "calibration_bound" in r}
    crashed = [n for n, r in conds.items() if "crashed" in r]
    if crashed:
        lines += ["", f"**Crashed** (the run raised; see Conditions): {', '.join(crashed)}."]
    if bounds:
        lines += [
            "",
            "## Calibration error against the perfect method (issue 13, item 6)",
            "",
            "The true tip projected through the true rig and triangulated with the nominal "
            "(tracked-with) rig: the error a perfect method cannot avoid.",
            "",
            "| condition | image shift (px RMS) | bound RMS | bound max | ours RMS | ours / bound "
            "| ours vs the bound's tip (RMS) |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
        ]
        for n, b in bounds.items():
            lines.append(
                f"| {n} | {b['image_shift_px']:.2f} | {b['bound_rms_mm']:.3f} | "
                f"{b['bound_max_mm']:.3f} | {b['ours_rms_mm']:.3f} | "
                f"{b['ratio_to_bound']:.2f} | {b['ours_vs_bound_rms_mm']:.3f} |"
            )
    draws = {n: r["calibration_draws"] for n, r in conds.items() if "calibration_draws" in r}
    if draws:
        lines += _draws_lines(draws)
    lines += [
        "",
        "## Targets (issue 13)",
        "",
        f"- RMS <= {ACCURACY_TARGET['rms_mm']} mm and max <= {ACCURACY_TARGET['max_mm']} mm "
        f"under: {', '.join(ACCURACY_TARGET['conditions'])}.",
        f"- calibration error: at most {CALIBRATION_RATIO_TARGET}x the perfect method's RMS.",
        f"- no silent error over 0.5 mm; at most {100 * DROPPED_TARGET:.0f} % of the frames "
        "where the catheter is fully in view dropped; 95 % coverage in "
        f"{100 * COVERAGE_TARGET[0]:.0f}-{100 * COVERAGE_TARGET[1]:.0f} %. "
        + _coverage_chance(doc),
        "",
        "## Conditions",
        "",
    ]
    for name, r in conds.items():
        params = "; ".join(
            f"{c['kind']}({', '.join(f'{k}={v}' for k, v in c.items() if k != 'kind')})"
            for c in r["conditions"]
        )
        lines.append(f"- **{name}**: {r['description']}. {params or 'no condition'}.")
        if "crashed" in r:
            lines.append(f"  - crashed: {r['crashed']}")
        elif r.get("dropped_reasons"):
            lines.append(f"  - first dropped: {r['dropped_reasons'][0]}")
    return "\n".join(lines) + "\n"
