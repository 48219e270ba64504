"""Is this frame's shape consistent with what we know? (issue 13: no wrong frame is ``ok``)

A tracker that closes a control loop must never hand out a confidently wrong tip. Every
tracked frame is checked against what is known independently of the fit:

* the fitted length against the catheter's length (a fragmentary silhouette fits a stub);
* the fitted base against the known base pose (the inserter does not move in a frame);
* the 3-D shape re-projected into every camera against that camera's mask: the shape must lie
  on the mask (``on_mask``), and the mask must be explained by the shape's tube
  (``unexplained``: mask pixels farther than the tube's image radius plus a margin);
* what the refinements from the silhouettes said: a refused refinement, or views that do not
  agree, leave a less certain frame;
* the tip's own covariance (:func:`with_uncertainty`): a frame whose tip may, by its 95 %
  ellipsoid, be farther off than ``[quality] tip_reach_m`` (views that disagree, a cap whose
  position along the axis the outline leaves open) is not ``ok`` whatever else it passes.
  The rig's stated calibration uncertainty is left out of this: it is the same in every frame
  (``check_tip_reach_rig_mm`` reports it).

A failed check makes the frame ``suspect`` (observers reject it, a controller must not act on
it). A refused refinement, a mask that holds more than the shape explains (a tool, a shadow)
while the shape lies on it, or a base hidden along the insertion axis (a sheath: the visible
body starts further along it and the lengths add up) make it ``degraded`` (usable, with
inflated noise). The checks cost
well under a millisecond: the centerline is projected at ~0.25 mm steps and the tube is drawn
only in the masks' bounding boxes.
"""

from __future__ import annotations

import sys
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.config import QualityConfig
from pipeline.refine_kernels import (
    mask_box_nb,
    polyline_points_nb,
    reproject_nb,
    unexplained_nb,
)
from pipeline.types import Catheter, LinkFit

_STEP_M = 2.5e-4  # centerline samples for the re-projection, about 3.5 px at BigMag's scale


@dataclass(frozen=True)
class Assessment:
    """A frame's quality, why, and the figures it was judged on."""

    quality: str  # "ok" | "degraded" | "suspect"
    reasons: tuple[str, ...] = ()
    metrics: Mapping[str, float] = field(default_factory=dict)

    @property
    def reason(self) -> str:
        return "; ".join(self.reasons)


def assess(
    fit: LinkFit,
    catheter: Catheter,
    T_world_base: np.ndarray,
    config: QualityConfig,
    *,
    masks: Mapping[str, np.ndarray] | None = None,
    cameras: Mapping | None = None,
    refinement_reasons: Sequence[str] = (),
    image_quality: Mapping[str, float] | None = None,
    empty_outside: Mapping[str, tuple[int, int, int, int]] | None = None,
) -> Assessment:
    """The quality of one frame's final fit (see the module docstring).

    ``masks`` and ``cameras`` (by camera name) enable the re-projection checks; without them
    (recordings that deliver clouds) only the length and the base are checked.
    ``image_quality``: the segmentation's figures (``Silhouettes.quality``); a camera whose
    silhouette's contrast-to-noise ratio ``{cam}_cnr`` is below ``config.min_cnr`` degrades
    the frame: at low contrast a threshold's outline lies inside the true one (a translucent
    tube's contrast fades toward its rim: 0.7-1 mm short at CNR 2.8), and where the
    segmentation placed the edge on the translucent tube's model instead (``{cam}_translucent``)
    the outline rests on that model, so the frame stays degraded with that reason.
    ``empty_outside``: per camera, a box (x0, y0, x1, y1) px outside which its mask is known
    to be empty (the ROI it was segmented in, ``segment(..., roi=)``): the mask's bounding box
    is then read in it only.
    """
    suspect: list[str] = []
    degraded: list[str] = list(refinement_reasons)
    metrics: dict[str, float] = {}
    C = _centerline(fit)
    length = float(np.sum(np.linalg.norm(np.diff(C, axis=0), axis=1)))
    T = np.asarray(T_world_base, dtype=np.float64)
    offset = C[0] - T[:3, 3]
    # a base hidden in a sheath or the inserter: the visible body starts further along the
    # insertion axis (base +z), and what is hidden plus what is seen is the catheter's length
    hidden = float(offset @ T[:3, 2])
    across = float(np.linalg.norm(offset - hidden * T[:3, 2]))
    tol_L = config.length_tol * catheter.length_m
    metrics["length_err_mm"] = (length - catheter.length_m) * 1e3
    metrics["base_err_mm"] = float(np.linalg.norm(offset)) * 1e3
    if (
        hidden > config.base_tol_m
        and across <= config.base_tol_m
        and abs(length + hidden - catheter.length_m) <= tol_L
    ):
        metrics["base_hidden_mm"] = hidden * 1e3
        degraded.append(f"the first {hidden * 1e3:.1f} mm hidden along the insertion axis")
    else:
        if abs(length - catheter.length_m) > tol_L:
            suspect.append(
                f"fitted length {length * 1e3:.1f} mm, "
                f"the catheter is {catheter.length_m * 1e3:.1f} mm"
            )
        if np.linalg.norm(offset) > config.base_tol_m:
            suspect.append(f"fitted base {np.linalg.norm(offset) * 1e3:.2f} mm from the known base")
    for name in masks or {}:
        cnr = (image_quality or {}).get(f"{name}_cnr", float("nan"))
        if np.isfinite(cnr) and cnr < config.min_cnr:
            metrics[f"{name}_cnr"] = float(cnr)
            if (image_quality or {}).get(f"{name}_translucent", 0.0) > 0:
                # the edge came from the translucent tube's modelled profile
                # (segmentation/translucent.py): unbiased on our renders, but it rests on that
                # model (a chord profile, the optics' blur), which a real tube may not follow
                degraded.append(
                    f"{name}: contrast-to-noise {cnr:.1f}, outline from the translucent-tube model"
                )
            else:
                degraded.append(f"{name}: contrast-to-noise {cnr:.1f}, the outline is biased")
    if masks and cameras:
        Cs = _resample(C, _STEP_M)  # once for all cameras
        for name, mask in masks.items():
            within = None if empty_outside is None else empty_outside.get(name)
            on, unexplained = _reprojection(
                Cs, catheter, cameras[name], mask, config.margin_px, within
            )
            metrics[f"{name}_on_mask"] = on
            metrics[f"{name}_unexplained"] = unexplained
            if on < config.min_on_mask:
                suspect.append(f"{name}: {100 * (1 - on):.0f} % of the shape off the mask")
            if unexplained > config.max_unexplained:
                # the shape lies on the mask, but the mask holds more (a tool, a shadow):
                # less certain, not wrong; with the shape off the mask as well, suspect
                degraded.append(f"{name}: {100 * unexplained:.0f} % of the mask unexplained")
    if suspect:
        return Assessment("suspect", tuple(suspect + degraded), metrics)
    if degraded:
        return Assessment("degraded", tuple(degraded), metrics)
    return Assessment("ok", (), metrics)


# chi^2 with 3 degrees of freedom at 0.95: the 95 % ellipsoid of a 3-D Gaussian is
# x^T C^-1 x <= 7.81, its longest semi-axis sqrt(7.81 lambda_max(C))
_CHI2_3_95 = 7.814727903251178


def tip_reach_m(cov_m2: np.ndarray | None) -> float:
    """The longest semi-axis (m) of the tip's 95 % ellipsoid: how far its covariance (3, 3) m^2
    says the tip may be off in the worst direction (NaN without a covariance)."""
    if cov_m2 is None:
        return float("nan")
    lam = float(np.linalg.eigvalsh(np.asarray(cov_m2, dtype=np.float64))[-1])
    return float(np.sqrt(_CHI2_3_95 * max(lam, 0.0)))


def with_uncertainty(
    judged: Assessment, cov_m2: np.ndarray | None, config: QualityConfig
) -> Assessment:
    """``judged`` with the tip's uncertainty checked: a tip whose 95 % ellipsoid reaches
    farther than ``config.tip_reach_m`` is ``degraded`` (an ``ok`` frame) or says so (any
    other). Why: a frame can pass every image check and still be far off, when the rig's
    views' disagreement or a cap the outline leaves free along its axis makes the tip this
    uncertain; an ``ok`` with a covariance of half a millimetre would be a confident
    claim the covariance itself does not make (issue 13: a doubtful frame says so). The
    caller passes the frame's own covariance (pipeline/vision.py: the rig's calibration share
    taken out)."""
    reach = tip_reach_m(cov_m2)
    metrics = {**judged.metrics, "tip_reach_mm": reach * 1e3}
    if not np.isfinite(reach) or reach <= config.tip_reach_m:
        return Assessment(judged.quality, judged.reasons, metrics)
    why = (
        f"tip uncertain: its 95 % ellipsoid reaches {reach * 1e3:.2f} mm "
        f"(> {config.tip_reach_m * 1e3:.2g} mm)"
    )
    quality = "degraded" if judged.quality == "ok" else judged.quality
    return Assessment(quality, (*judged.reasons, why), metrics)


def reprojection(
    centerline_world: np.ndarray,
    catheter: Catheter,
    camera,
    mask: np.ndarray,
    margin_px: float,
) -> tuple[float, float]:
    """(fraction of the centerline's samples that project onto the mask, fraction of the
    mask's pixels farther than the tube's image radius + ``margin_px`` from the projected
    centerline). A sample outside the image counts as off the mask."""
    C = _resample(np.asarray(centerline_world, dtype=np.float64), _STEP_M)
    return _reprojection(C, catheter, camera, mask, margin_px)


def _reprojection(C, catheter: Catheter, camera, mask: np.ndarray, margin_px: float, within=None):
    """:func:`reprojection` of the centerline already resampled at ``_STEP_M``."""
    m8 = np.ascontiguousarray(mask)
    m8 = m8.view(np.uint8) if m8.dtype == np.bool_ else (m8 != 0).view(np.uint8)
    C = np.ascontiguousarray(C, dtype=np.float64)
    # the samples' pixels, how many land on the mask (a sample outside the image does not),
    # and where the magnet starts along the arc (compiled: pipeline/refine_kernels.py)
    uv, n_on, k, z_body, z_mag = reproject_nb(
        C, camera.T_cam_world, camera.K, camera.dist, m8, float(catheter.magnet_length_m)
    )
    on_fraction = n_on / len(C) if len(C) else float("nan")
    # the mask's bounding box, kept for the tracking box (pipeline/vision.py reads it again)
    bx, by, bw, bh = mask_box(mask, keep=True, within=within)
    if bw == 0 or bh == 0:
        return float(on_fraction) if len(C) else 0.0, 1.0
    # the body and the magnet drawn each with its own image radius (at its nearest sample):
    # one radius for all would let the magnet's width explain a shadow beside the body;
    # the magnet from sample k on, each part including the joint sample k - 1 .. k
    f = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    tube = np.zeros((bh, bw), np.uint8)
    for lo, hi, radius_m, z_min in ((0, k + 1, catheter.body_radius_m, z_body), (max(k - 1, 0), len(C), catheter.magnet_radius_m, z_mag)):  # fmt: skip
        if not np.isfinite(z_min):
            continue
        r_px = float(f * radius_m / max(float(z_min), 1e-9))
        # the part's finite samples in the box's frame, 4 fractional bits (compiled: why,
        # ~8 small NumPy calls a part and camera)
        pts = polyline_points_nb(uv, lo, hi, float(bx), float(by))
        if len(pts) < 2:
            continue
        thickness = max(1, int(np.ceil(2.0 * (r_px + margin_px))))
        # the polyline is drawn at 1/16 px
        cv2.polylines(tube, [pts], False, 1, thickness, cv2.LINE_8, shift=4)
    n_mask, n_off = unexplained_nb(m8, tube, bx, by)
    unexplained = float(n_off / max(n_mask, 1))
    return float(on_fraction), unexplained


# the boxes kept by mask_box(keep=True): id -> (weak reference to the array, box)
_BOXES: dict[int, tuple[weakref.ref, tuple[int, int, int, int]]] = {}
_BOXES_KEPT = 8


def mask_box(
    mask: np.ndarray,
    *,
    keep: bool = False,
    reuse: bool = False,
    within: tuple[int, int, int, int] | None = None,
) -> tuple[int, int, int, int]:
    """``cv2.boundingRect`` (x, y, w, h) px of a mask's True (nonzero) pixels; (0, 0, 0, 0)
    when it has none. Rows of whole 8-byte words are read eight pixels at a time
    (pipeline/refine_kernels.py, ~8x faster on a 1936 px wide mask); other masks by OpenCV.

    ``keep``: the box read is kept for this array (the last few arrays); ``reuse``: a box
    kept for this very array is given (once) instead of reading it again. Why: the chain
    reads a frame's masks twice, the quality's re-projection (``keep``) and then the tracking
    box of the next frame (``reuse``, pipeline/vision.py), ~0.12 ms a mask, and nothing
    changes them in between; a kept box is taken once, so a later call reads afresh.
    ``within`` (x0, y0, x1, y1) px: the mask is known to be empty outside this box (the ROI
    it was segmented in), so only the box's rows and words are read (why: a tracked frame's
    ROI is a few percent of the image)."""
    if reuse:
        hit = _BOXES.pop(id(mask), None)
        if hit is not None and hit[0]() is mask:
            return hit[1]
    m = np.ascontiguousarray(mask)
    if m.ndim == 2 and m.itemsize == 1 and m.shape[1] % 8 == 0 and sys.byteorder == "little":
        m64 = m.view(np.uint8).view(np.uint64)
        if within is None:
            box = tuple(int(v) for v in mask_box_nb(m64))
        else:
            H, W = m.shape
            x0, y0 = min(max(int(within[0]), 0), W), min(max(int(within[1]), 0), H)
            x1, y1 = min(max(int(within[2]), x0), W), min(max(int(within[3]), y0), H)
            k0, k1 = x0 // 8, (x1 + 7) // 8
            bx, by, bw, bh = (int(v) for v in mask_box_nb(m64[y0:y1, k0:k1]))
            box = (bx + 8 * k0, by + y0, bw, bh) if bw > 0 else (0, 0, 0, 0)
    else:
        box = tuple(int(v) for v in cv2.boundingRect(m.view(np.uint8)))
    if keep:
        try:
            ref = weakref.ref(mask)
        except TypeError:  # not weakly referable: not kept
            return box
        _BOXES.pop(id(mask), None)
        while len(_BOXES) >= _BOXES_KEPT:
            _BOXES.pop(next(iter(_BOXES)))
        _BOXES[id(mask)] = (ref, box)
    return box


def _centerline(fit: LinkFit) -> np.ndarray:
    C = fit.centerline_world
    return np.asarray(fit.joints_world if C is None else C, dtype=np.float64)


def _resample(C: np.ndarray, step_m: float) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])
    if s[-1] <= 0:
        return C[:1]
    t = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / step_m)) + 1))
    return np.stack([np.interp(t, s, C[:, k]) for k in range(3)], axis=1)


__all__ = ["Assessment", "assess", "mask_box", "reprojection", "tip_reach_m", "with_uncertainty"]
