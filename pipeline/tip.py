"""Tip refinement from the silhouettes: the ring magnet's pose fitted to its image outline.

The carved cloud locates the magnet only to its voxels (0.5 mm) and a two-view carving adds a
phantom around any convex body (the visual hull of two views is larger than the solid), so the
fitted tip is biased by a few tenths of a millimetre. The silhouettes themselves are far more
precise (a pixel is ~0.07 mm at 300 mm with f ~ 4266 px) and the cameras are calibrated, so
this module fits the magnet directly to them:

* The magnet is a solid cylinder of known radius r and length L (``Catheter.magnet_*``) with
  its distal cap centre at the tip t and axis u. Under a pinhole camera the image of a cylinder
  is the convex hull of the images of its two cap circles (the same fact the renderer's
  silhouette uses, :mod:`pipeline.simulate.render`); the distortion model is applied to the rim
  points by ``Camera.project`` so the hull is that of the real camera (distortion is mild, the
  hull's edges are short chords).
* The observed outline is taken as "crack" points: midpoints between horizontally or
  vertically adjacent pixels on either side of the mask boundary, in a small ROI around the
  predicted magnet. Each is at most half a pixel from the true edge along its axis and unbiased
  on average, unlike the boundary pixels' centres (biased half a pixel inward).
* Residuals are the signed distances (px) of the crack points to the predicted hull; only
  points near the magnet's sides and distal cap are used (the proximal cap's outline is cut by
  the body). Gauss-Newton on 5 parameters (t and two tilts of u): a residual's derivative is
  minus the nearest hull edge's outward normal times the motion of that edge's point, which
  comes from the rim pixels' Jacobian (forward differences of ``Camera.project``). The points
  are re-selected every iteration with a gate (40, 15, 5, 3 px) narrowed once the pose has
  settled, which captures starts ~3 mm off and then drops the body's outline.
* Optionally (``fit_dilation``) each view's outline gets its own dilation at the last gate
  (px, outward; a weak 0.5 px prior; the covariance marginalises it): a segmentation's
  threshold moves every edge of a view alike. Off by default: on the imaging conditions of
  ``cathtrack validate imaging`` (40 frames) it cost the clean frames 15 % of their precision
  (RMS 0.006 -> 0.007 mm, the other rig 0.016 -> 0.021 mm) and gained the single-snapshot
  background's noise 6 % (0.016 -> 0.015 mm).
* At the last gate each camera's points are weighted by the inverse of their own residual
  variance times the residuals' correlation time along the outline (iteratively reweighted
  in its first two iterations, then held so that the steps converge): a camera whose outline
  disagrees with the other's pulls the shape less.
* The fit is refused (``ValueError``) when a silhouette does not show the magnet or the
  fitted outline misfits it by more than 0.6 px RMS (a pose stuck on the wrong outline) or
  1.5 times the outline's noise measured in that frame, whichever is larger (the residuals'
  scatter about their running mean along the outline, ``noise_px``; 0.2-0.28 px for a clean
  mask, so its gate is the 0.6 px of before). The misfit judged is the shape's: the part of the residuals that a rigid
  shift of one view explains is the views' disagreement (a calibration error, reported in
  ``disagreement_px``), not a reason to refuse below ``max_disagreement_px``.
* ``cov_world_m2``: the tip's covariance (3 x 3, m^2) from the last Gauss-Newton system, its
  points weighted as above (so ``n`` correlated points count as ``n / tau`` independent ones,
  :mod:`pipeline.uncertainty`), plus the rig's calibration uncertainty where the rig file gives
  it (``Camera.sigma_*``), propagated through the fit, plus two errors of the outline that its
  noise does not describe, measured in the frame: the residuals' systematic (smooth) misfit
  and each view's common outline offset (issue 13, item 5; :func:`_covariance`). Their raw
  (not positive-parted) estimates are kept in ``nuisance``, which a run pools over its frames
  (pipeline/uncertainty.py ``NuisancePool``).

The starting pose is the link fit's tip and last link direction. Measured (helix scenario,
40 frames spread over its 1640, segmented masks): tip error RMS 0.73 mm (max 2.36) for the link
fit, 0.0055 mm (max 0.015) refined; magnet axis 0.07 deg median (last link: 3.3 deg).
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
from numba import njit
from scipy.spatial import cKDTree

from calibration import Camera
from pipeline.refine_kernels import (
    camera_rows_nb,
    edge_distance_nb,
    rim_image_nb,
    rim_world_nb,
)
from pipeline.tip_kernels import cracks_words_nb, similarity_part_nb, tip_gauss_newton_nb
from pipeline.tip_views import refit_with_view_shifts, shift_prior_px2
from pipeline.types import Catheter, LinkFit
from pipeline.uncertainty import (
    CHI2_1_NULL_SD,
    MISFIT_NULL_SD_PX2,
    Nuisance,
    calibration_covariance,
    correlation_time,
    local_scatter,
    misfit_terms,
    offset_covariance,
    pixel_calibration_jacobian,
)

_FIT_DILATION = False
_COMPILED_LOOP = True  # the Gauss-Newton loop by pipeline/tip_kernels.py (tests compare)
_DILATION_PRIOR_PX = 0.5
_N_RIM = 48  # rim samples per cap: chord sagitta r (1 - cos(pi/48)) = 6.4 um for r = 3 mm
# radius of the polygon whose mean distance to the circle is zero (inscribed polygons
# under-estimate a circle by r (1 - cos) at the vertices' midpoints)
_RIM_SCALE = 1.0 + 0.5 * (1.0 / np.cos(np.pi / _N_RIM) - 1.0)


@dataclass(frozen=True)
class TipRefinement:
    """The magnet's pose fitted to the silhouettes.

    ``tip_world`` (3,) m: centre of the distal cap; ``direction_world`` (3,) unit axis (body to
    tip); ``rms_px`` per camera: RMS signed distance of the used outline points to the fitted
    outline; ``n_points`` per camera; ``shift_m``: distance from the fit's tip;
    ``converged``: the last Gauss-Newton step was below 2 um (0.03 px) after the last gate.
    ``cov_world_m2`` (3, 3) m^2: the tip's covariance (module docstring). Per camera:
    ``noise_px`` the outline's noise in this frame, ``disagreement_px`` the RMS of the
    residuals a small shift and turn of that view's image explains (its disagreement with the
    other views, e.g. from calibration error), ``misfit_px`` the RMS misfit left once that is
    removed (the dilation put back), ``dilation_px`` the outline's fitted outward offset;
    ``triangulated``: the tip is triangulated from the views' own images of it (they
    disagreed).
    """

    tip_world: np.ndarray
    direction_world: np.ndarray
    rms_px: Mapping[str, float] = field(default_factory=dict)
    n_points: Mapping[str, int] = field(default_factory=dict)
    shift_m: float = float("nan")
    converged: bool = False
    iterations: int = 0
    cov_world_m2: np.ndarray | None = None
    # the part of cov_world_m2 that the rig's stated calibration uncertainty adds (None where
    # the rig states none): common to every frame, so a frame's own doubt is the rest
    cov_calibration_world_m2: np.ndarray | None = None
    noise_px: Mapping[str, float] = field(default_factory=dict)
    disagreement_px: Mapping[str, float] = field(default_factory=dict)
    misfit_px: Mapping[str, float] = field(default_factory=dict)
    triangulated: bool = False
    dilation_px: Mapping[str, float] = field(default_factory=dict)
    # per camera (dx, dy) px: the image shift fitted to that view (pipeline/tip_views.py);
    # empty where the views agreed and one pose fitted both
    view_shift_px: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    # the misfit's and offsets' raw estimates behind cov_world_m2's positive-part terms
    # (pipeline/uncertainty.py Nuisance), which a sequence pools over its frames
    nuisance: tuple = ()


_PHI = np.linspace(0.0, 2.0 * np.pi, _N_RIM, endpoint=False)
_COS, _SIN = np.cos(_PHI)[:, None], np.sin(_PHI)[:, None]
_COS1, _SIN1 = _COS[:, 0].copy(), _SIN[:, 0].copy()  # contiguous, for the compiled loop


def _basis(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing unit ``u`` to a right-handed frame (continuous in u)."""
    x, y, z = u
    # u x (1, 0, 0) or u x (0, 1, 0), written out (np.cross costs more than the arithmetic)
    e1 = np.array([0.0, z, -y]) if abs(x) < 0.9 else np.array([-z, 0.0, x])
    e1 /= np.sqrt(e1 @ e1)
    a, b, c = e1
    return e1, np.array([y * c - z * b, z * a - x * c, x * b - y * a])


def _rim_world(tip: np.ndarray, u: np.ndarray, r: float, length: float) -> np.ndarray:
    """Rim samples (2 * _N_RIM, 3) of the distal cap (first half) and the proximal cap."""
    e1, e2 = _basis(u)
    ring = (r * _RIM_SCALE) * (_COS * e1 + _SIN * e2)
    out = np.empty((2 * _N_RIM, 3))
    out[:_N_RIM] = tip + ring
    out[_N_RIM:] = (tip - length * u) + ring
    return out


def _edge_distance(pts: np.ndarray, hull: np.ndarray, centre: np.ndarray, ang: np.ndarray):
    """:func:`_edge_distance_numpy` compiled (the same arithmetic, point by point)."""
    return edge_distance_nb(
        np.ascontiguousarray(pts, dtype=np.float64),
        np.ascontiguousarray(hull, dtype=np.float64),
        float(centre[0]),
        float(centre[1]),
        np.ascontiguousarray(ang, dtype=np.float64),
    )


def _edge_distance_numpy(pts: np.ndarray, hull: np.ndarray, centre: np.ndarray, ang: np.ndarray):
    """Signed distance (px, positive outside) of points (N, 2) to a convex polygon, the
    nearest edge (i, i + 1), the position on it (0..1) and the edge vector (N, 2).

    ``hull`` (H, 2) is ordered by increasing angle ``ang`` (H,) about ``centre``. A point near a
    convex outline is nearest to the edge whose angular sector (seen from the centre) holds it
    or to one of that edge's neighbours, so three edges per point are tested rather than all H.
    """
    H = hull.shape[0]
    vx, vy = hull[:, 0], hull[:, 1]
    nxt = np.arange(1, H + 1) % H
    ex, ey = vx[nxt] - vx, vy[nxt] - vy
    ee = np.maximum(ex * ex + ey * ey, 1e-300)
    px, py = pts[:, 0:1], pts[:, 1:2]
    # sector of edge (k, k + 1); before the first vertex's angle: the closing edge (H - 1)
    k = np.searchsorted(ang, np.arctan2(py[:, 0] - centre[1], px[:, 0] - centre[0])) - 1
    cand = (k[:, None] + _NEIGHBOURS) % H  # (N, 3)
    cx, cy = ex[cand], ey[cand]
    wx, wy = px - vx[cand], py - vy[cand]
    t = np.clip((wx * cx + wy * cy) / ee[cand], 0.0, 1.0)
    dx, dy = wx - t * cx, wy - t * cy
    d2 = dx * dx + dy * dy
    j = np.argmin(d2, axis=1)
    r = np.arange(pts.shape[0])
    dist = np.sqrt(d2[r, j])
    e_best = np.column_stack([cx[r, j], cy[r, j]])
    # vertices by increasing angle (image y down): the inside is where cross(e, w) > 0
    inside = (cx[r, j] * wy[r, j] - cy[r, j] * wx[r, j]) > 0
    return np.where(inside, -dist, dist), cand[r, j], t[r, j], e_best


_NEIGHBOURS = np.array([[-1, 0, 1]])


def _cracks(mask: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """Boundary crack midpoints (N, 2) (x, y pixel coordinates) inside the ROI [x0, x1) x [y0, y1):
    those between horizontal neighbours (row by row), then those between vertical ones."""
    if x1 <= x0 or y1 <= y0:
        return np.zeros((0, 2))
    full = mask if isinstance(mask, np.ndarray) else np.asarray(mask)
    if (
        full.dtype == np.bool_
        and full.ndim == 2
        and full.shape[1] % 8 == 0
        and full.flags.c_contiguous
        and sys.byteorder == "little"
        and 0 <= x0
        and 0 <= y0
        and x1 <= full.shape[1]
        and y1 <= full.shape[0]
    ):
        # the whole mask's rows as words of eight pixels, and one pixel on (views, no copy;
        # why: see pipeline/tip_kernels.py cracks_words_nb)
        h, w = full.shape
        m64_next = np.ndarray((h, w // 8 - 1), np.uint64, buffer=full, offset=1, strides=(w, 8))
        return cracks_words_nb(full.view(np.uint64), m64_next, int(x0), int(y0), int(x1), int(y1))
    m = np.asarray(mask[y0:y1, x0:x1], dtype=bool)
    if m.size == 0:
        return np.zeros((0, 2))
    return _cracks_nb(m, float(x0), float(y0))


@njit(cache=True)
def _cracks_nb(m, x0, y0):
    """:func:`_cracks_numpy` compiled: one pass to count, one to fill, in the same order."""
    h, w = m.shape
    n = 0
    for y in range(h):
        for x in range(w - 1):
            if m[y, x] != m[y, x + 1]:
                n += 1
    nv = 0
    for y in range(h - 1):
        for x in range(w):
            if m[y, x] != m[y + 1, x]:
                nv += 1
    out = np.empty((n + nv, 2))
    i = 0
    for y in range(h):
        for x in range(w - 1):
            if m[y, x] != m[y, x + 1]:
                out[i, 0] = x + 0.5 + x0
                out[i, 1] = y + y0
                i += 1
    for y in range(h - 1):
        for x in range(w):
            if m[y, x] != m[y + 1, x]:
                out[i, 0] = x + x0
                out[i, 1] = y + 0.5 + y0
                i += 1
    return out


def _cracks_numpy(mask: np.ndarray, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
    """Reference of :func:`_cracks` (NumPy), kept for the tests."""
    m = np.asarray(mask[y0:y1, x0:x1], dtype=bool)
    hy, hx = np.nonzero(m[:, 1:] != m[:, :-1])
    vy, vx = np.nonzero(m[1:, :] != m[:-1, :])
    return np.concatenate(
        [
            np.column_stack([hx + 0.5 + x0, hy + float(y0)]),
            np.column_stack([vx + float(x0), vy + 0.5 + y0]),
        ]
    )


def _near_body(cam: Camera, pts: np.ndarray, body_world: np.ndarray, r: float) -> np.ndarray:
    """Which pixels (N, 2) lie on the image of a tube of radius ``r`` about ``body_world``
    (K, 3) (within its half-width + 2 px), resampled every 0.1 mm (~1.4 px) for the test."""
    seg = np.linalg.norm(np.diff(body_world, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.arange(0.0, s[-1] + 1e-12, 1e-4)
    B = np.column_stack([np.interp(u, s, body_world[:, a]) for a in range(3)])
    uv = cam.project(B)
    ok = np.all(np.isfinite(uv), axis=1)
    if not ok.any():
        return np.zeros(pts.shape[0], dtype=bool)
    f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
    half = f * r / cam.to_camera(B[ok])[:, 2]
    d, j = cKDTree(uv[ok]).query(pts)
    return d <= half[j] + 2.0


def _pose(x: np.ndarray, u0: np.ndarray, e1: np.ndarray, e2: np.ndarray):
    u = u0 + x[3] * e1 + x[4] * e2
    return x[:3], u / np.linalg.norm(u)


def refine_tip(
    fit: LinkFit,
    masks: Mapping[str, np.ndarray],
    cameras: Mapping[str, Camera],
    catheter: Catheter,
    *,
    iterations: int = 20,
    gate_px: tuple[float, ...] = (40.0, 15.0, 5.0, 3.0),
    roi_margin_m: float = 1.5e-3,
    min_points: int = 30,
    gate_settle_m: float = 50e-6,
    max_rms_px: float = 0.6,
    max_disagreement_px: float = 3.0,
    reweight: bool = True,
    triangulate_disagreement: bool = True,
    fit_view_shifts: bool = True,
    fit_dilation: bool = _FIT_DILATION,
    occluders_world: np.ndarray | None = None,
) -> TipRefinement:
    """Refine the tip (distal cap centre of the magnet) by fitting the magnet's outline.

    ``fit``: the link fit of the frame (its ``tip_world`` and last link direction start the
    search); ``masks`` and ``cameras`` by camera name (the silhouettes the cloud was carved
    from). ``gate_px``: outline points farther than this from the predicted outline are
    ignored, one value per Gauss-Newton iteration (the last repeats). Raises ``ValueError``
    when the magnet leaves a camera's image, a camera's silhouette has too few outline points
    near the magnet, fewer than two cameras support the fit, or the fitted outline misfits a
    silhouette by more than ``max_rms_px`` RMS or 1.5 times its outline noise, whichever is
    larger, or one view's outline is shifted against the others' beyond what the rig's stated
    calibration allows (or, where it states none, by more than ``max_disagreement_px`` RMS).
    ``reweight``: weigh each camera by its own residuals at the last gate (module docstring);
    ``fit_view_shifts``: where the views disagree, fit one magnet and a shift of each view's
    image (pipeline/tip_views.py); ``fit_dilation``: fit each view's dilation (off);
    ``triangulate_disagreement``: without the shifts, triangulate the tip when the views
    disagree. ``gate_settle_m``: a gate is narrowed once the Gauss-Newton step falls below it
    (or after 4 iterations at it). A pose that moved further than ``roi_margin_m`` from the
    start saw its outline through an ROI placed about the start, which may have cut it: it
    is refined once more from where it ended (the first result kept if that one is refused).
    ``occluders_world``: centerline points (K, 3) m of body parts that may cross the magnet's
    image (e.g. the refined body of :mod:`pipeline.centerline`, up to ~a magnet radius before
    the magnet); outline points within the body's image half-width + 2 px of their image are
    the body's, not the magnet's, and are not used.
    Example: ``refine_tip(fit, silhouettes.masks, rig.cameras, recording.catheter).tip_world``.
    """
    kw = dict(
        iterations=iterations, gate_px=gate_px, roi_margin_m=roi_margin_m,
        min_points=min_points, gate_settle_m=gate_settle_m, max_rms_px=max_rms_px,
        max_disagreement_px=max_disagreement_px, reweight=reweight,
        triangulate_disagreement=triangulate_disagreement, fit_view_shifts=fit_view_shifts,
        fit_dilation=fit_dilation, occluders_world=occluders_world,
    )  # fmt: skip
    first = _refine_tip_once(fit, masks, cameras, catheter, **kw)
    if not first.shift_m > roi_margin_m:
        return first
    from pipeline.fitting import linkfit_from_joints

    L = float(catheter.magnet_length_m)
    t, u = first.tip_world, first.direction_world
    try:
        again = _refine_tip_once(
            linkfit_from_joints(np.stack([t - L * u, t])), masks, cameras, catheter, **kw
        )
    except ValueError:
        return first
    tip0 = np.asarray(fit.tip_world, dtype=np.float64)
    return replace(
        again,
        shift_m=float(np.linalg.norm(again.tip_world - tip0)),
        iterations=first.iterations + again.iterations,
    )


def _refine_tip_once(
    fit: LinkFit,
    masks: Mapping[str, np.ndarray],
    cameras: Mapping[str, Camera],
    catheter: Catheter,
    *,
    iterations: int,
    gate_px: tuple[float, ...],
    roi_margin_m: float,
    min_points: int,
    gate_settle_m: float,
    max_rms_px: float,
    max_disagreement_px: float,
    reweight: bool,
    triangulate_disagreement: bool,
    fit_view_shifts: bool,
    fit_dilation: bool,
    occluders_world: np.ndarray | None,
) -> TipRefinement:
    """One refinement from ``fit`` with :func:`refine_tip`'s keywords (all of them: their
    defaults are stated there only)."""
    r = float(catheter.magnet_radius_m)
    length = float(catheter.magnet_length_m)
    if not (r > 0 and length > 0):
        raise ValueError(
            f"refine_tip needs a magnet of positive radius and length, got r={r}, L={length}"
        )
    names = [n for n in cameras if n in masks]
    if len(names) < 2:
        raise ValueError(
            f"refine_tip needs silhouettes of at least two cameras; got masks for {list(masks)}"
        )
    tip0 = np.asarray(fit.tip_world, dtype=np.float64)
    u0 = np.asarray(fit.directions_world[-1], dtype=np.float64)
    u0 = u0 / np.linalg.norm(u0)
    if not (np.all(np.isfinite(tip0)) and np.all(np.isfinite(u0))):
        raise ValueError("refine_tip: the fit's tip or last link direction is not finite")
    e1, e2 = _basis(u0)

    # the outline points of each camera, from an ROI around the magnet's (widened) image
    pts: dict[str, np.ndarray] = {}
    roi = _rim_world(tip0 + roi_margin_m * u0, u0, r + roi_margin_m, length + 2 * roi_margin_m)
    for n in names:
        cam, mask = cameras[n], masks[n]
        h, w = mask.shape[:2]
        uv = cam.project(roi)
        if not np.all(np.isfinite(uv)):
            raise ValueError(f"refine_tip: camera {n!r}: the magnet is behind the camera")
        x0, y0 = np.floor(uv.min(axis=0)).astype(int)
        x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
        if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
            raise ValueError(
                f"refine_tip: camera {n!r}: the magnet's image [{x0},{x1})x[{y0},{y1}) leaves "
                f"the {w}x{h} image"
            )
        c = _cracks(mask, x0, y0, x1, y1)
        if occluders_world is not None and len(occluders_world) and c.shape[0]:
            c = c[~_near_body(cam, c, np.asarray(occluders_world, float), catheter.body_radius_m)]
        if c.shape[0] < min_points:
            raise ValueError(
                f"refine_tip: camera {n!r}: {c.shape[0]} outline points near the magnet "
                f"(need {min_points}); the silhouette does not show it"
            )
        pts[n] = c

    steps = np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4])
    h_world_m = 1e-6  # world step of the projection's differences
    x = np.concatenate([tip0, [0.0, 0.0]])
    last: dict[str, np.ndarray] = {}
    lin: dict[str, tuple[np.ndarray, ...]] = {}  # J rows, normals, order, points
    dilation = dict.fromkeys(names, 0.0)  # per camera: the outline's outward offset, px
    if _COMPILED_LOOP and not fit_dilation:
        # the loop below, compiled (pipeline/tip_kernels.py; why: its Python per-camera
        # bookkeeping cost more than its arithmetic)
        x, it, converged = _compiled_loop(
            x, u0, e1, e2, r, length, steps, h_world_m, cameras, names, pts, gate_px,
            iterations, min_points, gate_settle_m, reweight, last, lin,
        )  # fmt: skip
    else:
        x, it, converged = _python_loop(
            x, u0, e1, e2, r, length, steps, h_world_m, cameras, names, pts, gate_px,
            iterations, min_points, gate_settle_m, reweight, fit_dilation, last, lin, dilation,
        )  # fmt: skip
    noise, shift_px, shape_rms, tau = _outline_figures(names, last, lin, dilation)
    # views that disagree beyond what the outline's noise explains (a calibration error): the
    # one magnet's outline cannot fit both, and the joint fit bends its axis and length to
    # share the disagreement, which moves the tip by several times what the error does to a
    # point. Then one consistent magnet is fitted with a shift of each view's image
    # (pipeline/tip_views.py), its prior the rig's stated calibration covariance
    significant = [
        shift_px[n] > _DISAGREE_SIGMAS * noise[n] * np.sqrt(4.0 * tau[n] / max(last[n].size, 1))
        for n in names
    ]
    view_shift: dict[str, np.ndarray] = {}
    shift_joint = shift_px
    # (or where the joint fit's shape misfits beyond its gate: its compromise shows as outline
    # noise as much as a shift; not otherwise: on views that agree the shifts' freedom only
    # costs the tip precision, 9 -> 37 um on an exact render)
    over_gate = any(shape_rms[n] > max(max_rms_px, _GATE_PER_NOISE * noise[n]) for n in names)
    if fit_view_shifts and (over_gate or any(significant)) and not fit_dilation:
        t_joint, _ = _pose(x, u0, e1, e2)
        prior = {n: shift_prior_px2(cameras[n], t_joint, shift_px[n]) for n in names}
        x, view_shift, last, lin, it2, converged = refit_with_view_shifts(
            x, u0, e1, e2, r * _RIM_SCALE, length, steps, h_world_m, cameras, names, pts,
            gate_px[-1], prior, _COS1, _SIN1, _N_RIM, _point_variance, min_points,
        )  # fmt: skip
        it += it2
        noise_joint, shift_joint = noise, shift_px
        noise, shift_px, shape_rms, tau = _outline_figures(names, last, lin, dilation)
        # the outline's noise is at most what either fit leaves (the refit takes its points
        # afresh at the last gate: an occluder's edge there would raise it, and the gate
        # with it)
        noise = {n: min(noise[n], noise_joint[n]) for n in names}
        # the disagreement is now the fitted shift itself (what is left is the shape's)
        shift_px = {n: float(np.hypot(*view_shift[n])) for n in names}
    t, u = _pose(x, u0, e1, e2)
    rms = {n: float(np.sqrt(np.mean(last[n] ** 2))) for n in names}
    # crack points lie within half a pixel of the true edge (scatter ~0.25 px on a fitted
    # outline of a clean mask); a pose stuck on the body's or another part's outline leaves a
    # larger misfit (0.7-1.7 px from starts 2-4 mm off). The gate follows the outline's noise
    # in this frame (a noisy segmentation scatters its edges more), and it judges the shape's
    # misfit: a shift of one view against the other is a calibration error, reported
    # (``disagreement_px``), not a reason to refuse
    gates = {n: max(max_rms_px, _GATE_PER_NOISE * noise[n]) for n in names}
    worst = max(names, key=lambda n: shape_rms[n] / gates[n])
    if shape_rms[worst] > gates[worst]:
        raise ValueError(
            f"refine_tip: camera {worst!r}: the magnet's outline misfits the silhouette by "
            f"{shape_rms[worst]:.2f} px RMS (> {gates[worst]:.2f} px at outline noise "
            f"{noise[worst]:.2f} px) after {it} iterations"
        )
    # a fitted shift beyond what the rig's stated calibration allows (its prior's 99.9 %
    # ellipse: a wrong outline, e.g. an occluder's edge, taken for a calibration error) or,
    # with no shift fitted or no calibration stated, a joint fit's disagreement beyond
    # max_disagreement_px: the views do not show one magnet
    for n in names:
        if view_shift and cameras[n].has_calibration_sigma:
            m2 = float(view_shift[n] @ np.linalg.solve(prior[n], view_shift[n]))
            if m2 > _SHIFT_CHI2:
                raise ValueError(
                    f"refine_tip: camera {n!r}: the magnet's outline is {shift_px[n]:.2f} px "
                    f"off the other views' ({np.sqrt(m2):.1f} sigma of the rig's stated "
                    f"calibration, > {np.sqrt(_SHIFT_CHI2):.1f})"
                )
        elif shift_joint[n] > max_disagreement_px:
            # (judged on the joint fit's similarity, as max_disagreement_px was set for)
            raise ValueError(
                f"refine_tip: camera {n!r}: the magnet's outline is {shift_joint[n]:.2f} px "
                f"off the other views' (> {max_disagreement_px:g} px)"
            )
    counts = {n: int(last[n].size) for n in names}
    wts = {n: 1.0 / (max(float(np.mean(last[n] ** 2)), 1e-4) * tau[n]) for n in names}
    parts: dict[str, np.ndarray] = {}
    cov5 = _covariance(
        lin, wts, names, cameras, t, length, fit_dilation, residuals=last, parts=parts
    )
    # views that disagree and no shifts fitted (``fit_view_shifts`` off): the tip is each
    # view's own image of it (the fitted tip's projection moved by that view's similarity),
    # triangulated with equal weights per camera, as the perfect method of issue 13 (item 6)
    # does with the true images. With the shifts fitted the pose is that already.
    tip_world = t.copy()
    triangulated = bool(triangulate_disagreement and any(significant) and not view_shift)
    if triangulated:
        tip_world = _triangulated_tip(lin, last, names, cameras, t)
    return TipRefinement(
        tip_world=tip_world,
        direction_world=u,
        rms_px=rms,
        n_points=counts,
        shift_m=float(np.linalg.norm(tip_world - tip0)),
        converged=converged,
        iterations=it,
        cov_world_m2=cov5[:3, :3].copy(),
        cov_calibration_world_m2=(
            parts["calibration"][:3, :3].copy() if "calibration" in parts else None
        ),
        noise_px=noise,
        disagreement_px=shift_px,
        misfit_px=shape_rms,
        triangulated=triangulated,
        dilation_px=dict(dilation),
        view_shift_px={n: (float(v[0]), float(v[1])) for n, v in view_shift.items()},
        nuisance=parts.get("nuisance", ()),
    )


def _python_loop(
    x, u0, e1, e2, r, length, steps, h_world_m, cameras, names, pts, gate_px,
    iterations, min_points, gate_settle_m, reweight, fit_dilation, last, lin, dilation,
):  # fmt: skip
    """The Gauss-Newton loop of :func:`refine_tip` in Python (with the per-view dilation;
    the reference of the compiled one): fills ``last`` (residuals), ``lin`` (rows, normals,
    order, points) per camera and ``dilation``; returns (x, iterations, converged)."""
    converged = False
    it = 0
    weight = dict.fromkeys(names, 1.0)  # per camera: 1 / (its points' variance x tau)
    g, at_gate = 0, 0  # current gate and iterations spent at it
    for it in range(1, iterations + 1):  # noqa: B007 (the count is reported)
        gate = gate_px[g]
        rows, rhs = [], []
        # the rim, its world Jacobian (tip: identity; tilts: forward differences of
        # ``steps``) and the axis ends, compiled (why: see pipeline/refine_kernels.py)
        rim, Jw, axis_ends, _, _ = rim_world_nb(
            x, u0, e1, e2, r * _RIM_SCALE, length, _COS[:, 0], _SIN[:, 0], steps
        )
        for n in names:
            cam = cameras[n]
            # pixels of the rim and their Jacobian (2 * _N_RIM, 2, 5): the world Jacobian of
            # the rim through the projection's (forward differences of h_world_m)
            uv, Juv, a_img = rim_image_nb(
                rim, Jw, axis_ends, cam.T_cam_world, cam.K, cam.dist, h_world_m
            )
            hidx = cv2.convexHull(uv.astype(np.float32), returnPoints=False)[:, 0]
            P = pts[n]
            # the points within the gate of the predicted hull, of those the magnet's (off
            # the proximal part of the image axis, where the body's outline joins the cap,
            # unless the view is nearly end-on), their signed distances to the hull, normals
            # and rows: d = n . (p - q), q = (1 - s) a + s b on the nearest edge, so
            # dd/dx = -n . ((1 - s) da/dx + s db/dx) (the change of n and s does not enter to
            # first order); ordered along the outline by hull edge (by angle) and position
            d, nrm, Jn, along, P_kept, keep_gate = camera_rows_nb(
                P, uv, hidx.astype(np.int64), Juv, a_img, float(gate), _N_RIM
            )
            if d.size < min_points:
                raise ValueError(
                    f"refine_tip: camera {n!r}: {int(d.size)} outline points within "
                    f"{gate:g} px of the predicted magnet (need {min_points})"
                )
            # gates shrink: points outside this one are not looked at again
            pts[n] = P[keep_gate]
            last[n] = d
            if fit_dilation and g == len(gate_px) - 1:
                d = d - dilation[n]
                last[n] = d
            lin[n] = (Jn, nrm, along, P_kept)
            if reweight and g == len(gate_px) - 1 and at_gate < 2:
                # at the last gate the points are the magnet's: weigh each camera by its own
                # misfit (iteratively reweighted least squares), so that a camera whose
                # outline disagrees with the other's (a calibration error) pulls less
                weight[n] = 1.0 / _point_variance(d[lin[n][2]])
            sw = np.sqrt(weight[n])
            rows.append(sw * Jn)
            rhs.append(sw * d)
        J = np.vstack(rows)
        f0 = np.concatenate(rhs)
        # tilt columns scaled to metres at the magnet's length for a balanced system
        D = np.array([1.0, 1.0, 1.0, 1.0 / length, 1.0 / length])
        dil_on = fit_dilation and g == len(gate_px) - 1
        if dil_on:
            # each view's outline pushed outward by its own dilation (px): d -> d - delta_c
            sizes = [len(rr) for rr in rhs]
            E = np.zeros((J.shape[0], len(names)))
            o = 0
            for k, n in enumerate(names):
                E[o : o + sizes[k], k] = -np.sqrt(weight[n])
                o += sizes[k]
            J = np.hstack([J, E])
            D = np.concatenate([D, np.full(len(names), 1e4)])
        JD = J * D
        A, rhs_ne = JD.T @ JD, -(JD.T @ f0)
        if dil_on:
            # a weak prior on the dilations (0.5 px): a view that sees the magnet nearly
            # end-on cannot tell its dilation from its depth
            for k, n in enumerate(names):
                A[5 + k, 5 + k] += D[5 + k] ** 2 / _DILATION_PRIOR_PX**2
                rhs_ne[5 + k] -= D[5 + k] * dilation[n] / _DILATION_PRIOR_PX**2
        try:  # normal equations of a 5-parameter problem (well conditioned after scaling)
            delta = D * np.linalg.solve(A, rhs_ne)
        except np.linalg.LinAlgError as exc:
            raise ValueError(
                "refine_tip: the outline points do not determine the magnet's pose"
            ) from exc
        if dil_on:
            for k, n in enumerate(names):
                dilation[n] += delta[5 + k]
            delta = delta[:5]
        x = x + delta
        step_m = max(np.linalg.norm(delta[:3]), np.linalg.norm(delta[3:]) * length)
        at_gate += 1
        if g == len(gate_px) - 1:
            if step_m < 2e-6:
                converged = True
                break
        # a wide gate holds until the pose has settled (the start may be millimetres off):
        # then the next, narrower one rejects the body's and the phantom's outline
        elif step_m < gate_settle_m or at_gate >= 4:
            g, at_gate = g + 1, 0
    return x, it, converged


def _compiled_loop(
    x, u0, e1, e2, r, length, steps, h_world_m, cameras, names, pts, gate_px,
    iterations, min_points, gate_settle_m, reweight, last, lin,
):  # fmt: skip
    """:func:`_python_loop` without the dilation, by pipeline/tip_kernels.py; the same
    errors."""
    cams = [cameras[n] for n in names]
    off = np.concatenate([[0], np.cumsum([pts[n].shape[0] for n in names])]).astype(np.int64)
    status, x, it, converged, cnt, d, Jn, nrm, along, Pk, bad = tip_gauss_newton_nb(
        np.ascontiguousarray(x, dtype=np.float64),
        u0, e1, e2, r * _RIM_SCALE, length, _COS1, _SIN1, steps,
        h_world_m,
        np.stack([c.T_cam_world for c in cams]), np.stack([c.K for c in cams]),
        np.stack([c.dist for c in cams]),
        np.ascontiguousarray(np.concatenate([pts[n] for n in names]), dtype=np.float64),
        off, np.asarray(gate_px, dtype=np.float64), int(iterations), int(min_points),
        float(gate_settle_m), bool(reweight),
    )  # fmt: skip
    if status == 1:
        raise ValueError(
            f"refine_tip: camera {names[bad[0]]!r}: {int(bad[1])} outline points within "
            f"{bad[2]:g} px of the predicted magnet (need {min_points})"
        )
    if status == 2:
        raise ValueError("refine_tip: the outline points do not determine the magnet's pose")
    for k, n in enumerate(names):
        sl = slice(off[k], off[k] + cnt[k])
        last[n] = d[sl].copy()
        lin[n] = (Jn[sl].copy(), nrm[sl].copy(), along[sl].copy(), Pk[sl].copy())
    return x, int(it), bool(converged)


# chi-square of 2 degrees of freedom at 99.9 %: a view's fitted shift against its prior
_SHIFT_CHI2 = 13.8
# a view's disagreement (the RMS its similarity explains) is significant beyond this many
# times what the outline's noise alone gives it (noise x sqrt(4 parameters x tau / points))
_DISAGREE_SIGMAS = 3.0


def _triangulated_tip(lin, last, names, cameras, t: np.ndarray) -> np.ndarray:
    """The tip (3,) from each view's own image of it: the fitted tip's projection moved by
    the similarity (about it) that best fits that view's residuals, shrunk towards none along
    directions fewer than ~10 outline points see (a shift along the magnet's image axis rests
    on its cap alone), then triangulated with equal weights (Gauss-Newton from t)."""
    uv = {}
    for n in names:
        _, nrm, _, P = lin[n]
        c = cameras[n].project(t[None])[0]
        q = P - c
        turn = nrm[:, 1] * q[:, 0] - nrm[:, 0] * q[:, 1]
        scale = max(float(np.sqrt(np.mean(np.sum(q * q, axis=1)))), 1.0)
        A = np.column_stack(
            [nrm[:, 0], nrm[:, 1], np.einsum("ij,ij->i", nrm, q) / scale, turn / scale]
        )
        beta = np.linalg.solve(A.T @ A + 10.0 * np.eye(4), A.T @ last[n])
        uv[n] = c + beta[:2]
    x = t.copy()
    h = 1e-6
    for _ in range(3):
        rows, res = [], []
        for n in names:
            pr = cameras[n].project(np.vstack([x, x + h * np.eye(3)]))
            rows.append(((pr[1:] - pr[0]) / h).T)
            res.append(pr[0] - uv[n])
        J, r = np.vstack(rows), np.concatenate(res)
        x = x - np.linalg.solve(J.T @ J, J.T @ r)
    return x


# the gate on the shape's misfit in units of the outline's noise in the frame. A fitted
# outline misfits by its noise (measured: 1.0-1.2x on noisy outlines, tests/test_tip.py), a
# pose on the wrong outline by more (1.8-2.4x); a clean mask's noise is 0.2-0.28 px, so its
# gate stays max_rms_px (0.6 px)
_GATE_PER_NOISE = 1.5


def outline_misfit_ratio(tip: TipRefinement, max_rms_px: float = 0.6) -> float:
    """The worst camera's whole outline residual (``rms_px``: after any fitted view shift) over
    the gate that :func:`refine_tip` applies to the shape's part of it (``max_rms_px``, or
    1.5x the outline's noise in the frame). Above 1 the pose passed the gate only because a
    view's shift and turn took up its misfit: a local minimum as likely as a calibration
    error (other rig, frame 7 of ``validate imaging``: 1.27 px at 0.25 px noise, tip 0.37 mm
    off), which a second start decides."""
    return max(
        tip.rms_px[n] / max(max_rms_px, _GATE_PER_NOISE * tip.noise_px.get(n, 0.0))
        for n in tip.rms_px
    )


# outline points over which the noise is told from the misfit: ~12 px of outline, longer than
# a noisy edge's wobble (a few px) and shorter than the magnet's sides and cap (~80-130 px)
_NOISE_WINDOW = 25


def _outline_figures(names, last, lin, dilation):
    """Per camera: the outline's noise in this frame (scatter about its running mean along
    the outline), the residuals' correlation time, the RMS of the part of the residuals a
    small shift and turn of the view's image explains (the views' disagreement) and the
    misfit left once it is removed (the shape's own): (noise, shift, shape, tau) by camera."""
    noise, shift_px, shape_rms, tau = {}, {}, {}, {}
    for n in names:
        _, nrm, order, _ = lin[n]
        noise[n] = local_scatter(last[n][order], _NOISE_WINDOW)
        tau[n] = correlation_time(last[n][order])
        # (what a calibration error does to the view; a motion along a direction few normals
        # see is not resolved and does not count), judged with the view's fitted dilation put
        # back: a segmentation's threshold leaves a tenth or two of a pixel, the body's
        # outline taken for the magnet's more
        raw = last[n] + dilation[n]
        sb = _similarity_part(lin[n][3], nrm, raw)
        shift_px[n] = float(np.sqrt(np.mean(sb**2)))
        shape_rms[n] = float(np.sqrt(np.mean((raw - sb) ** 2)))
    return noise, shift_px, shape_rms, tau


def _similarity_part(pts: np.ndarray, nrm: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The least-squares part of the residuals r (N,) px that a small shift b and turn a of
    the image about the points' centroid c explain: a point p moves by b + a perp(p - c), its
    residual by n . that. (No scale: it would take a dilation, i.e. the body's outline taken
    for the magnet's, for a disagreement.) Only a shift where the normals do not turn round
    the outline (points on one straight edge, whose distances a turn would reproduce).
    Compiled (pipeline/tip_kernels.py; the NumPy version is kept in tests/test_tip.py)."""
    return similarity_part_nb(
        np.ascontiguousarray(pts, dtype=np.float64),
        np.ascontiguousarray(nrm, dtype=np.float64),
        np.ascontiguousarray(r, dtype=np.float64),
    )


def _point_variance(r_ordered: np.ndarray) -> float:
    """A camera's per-point residual variance (px^2) times the residuals' correlation time
    along the outline: the variance an independent point would need to carry the same
    information (pipeline/uncertainty.py)."""
    var = float(np.mean(r_ordered**2))
    return max(var, 1e-4) * correlation_time(r_ordered)


def _covariance(
    lin, wts, names, cameras, tip_world, length, dilation=False, residuals=None, parts=None
) -> np.ndarray:
    """Covariance (5, 5) of the pose [t (m), tilts] from the last Gauss-Newton system.

    Each camera's points are weighted by the inverse of their variance times their correlation
    time (:func:`_point_variance`), so ``H = sum_c J_c^T J_c / (var_c tau_c)`` is the information
    of the outline and ``H^-1`` the pose's covariance (Gauss-Newton at the solution). The rig's
    calibration uncertainty, where the rig file gives it, adds ``S_c Sigma_c S_c^T``: a
    calibration error moves camera c's image of the magnet (rigidly, over its few mm) by
    ``G_c dp`` px, each residual by ``-n_i . G_c dp``, and the pose by ``H^-1 J_c^T W_c N_c G_c
    dp``. With the final ``residuals`` (per camera, px) it adds what the outline's noise does
    not describe (pipeline/uncertainty.py): the systematic misfit, an error correlated over
    the noise window (``_NOISE_WINDOW``) measured from the residuals' lag products, by the sandwich
    ``H^-1 (sum_c w_c^2 sigma_s,c^2 J_c^T K J_c) H^-1``; and each view's common outline offset
    (a threshold off a blurred edge's middle), unless the fit already has it (``dilation``).
    ``parts``: a dict that receives the calibration's share (5, 5) as ``"calibration"`` and
    the misfit's and offsets' raw estimates (the tip's 3 x 3 block) as ``"nuisance"``
    (pipeline/uncertainty.py ``Nuisance``: what a sequence pools, ``NuisancePool``)."""
    H = np.zeros((5, 5))
    rows = {}
    for n in names:
        # a view's fitted dilation (a constant of its residuals) eliminated: its rows centred
        rows[n] = lin[n][0] - lin[n][0].mean(axis=0) if dilation else lin[n][0]
        H += wts[n] * (rows[n].T @ rows[n])
    # tilt columns scaled to metres at the magnet's length, as in the solve
    D = np.array([1.0, 1.0, 1.0, 1.0 / length, 1.0 / length])
    Hinv = D[:, None] * np.linalg.inv(D[:, None] * H * D[None, :]) * D[None, :]
    cov = Hinv.copy()
    nuisance = []  # the positive-part terms before their positive part (NuisancePool)
    if residuals is not None:
        for n in names:
            order = lin[n][2]
            Jo = rows[n][order]
            # the view's block of the fit's hat matrix is (w J H^-1) J^T: what it absorbs
            s2, gram = misfit_terms(
                Jo, residuals[n][order], _NOISE_WINDOW, hat_rows=wts[n] * Jo @ Hinv
            )
            unit = Hinv @ (wts[n] ** 2 * gram) @ Hinv
            if s2 > 0.0:
                cov += s2 * unit
            nuisance.append(Nuisance(f"misfit:{n}", s2, MISFIT_NULL_SD_PX2, unit[:3, :3].copy()))
        if not dilation:
            a2, v, S = offset_covariance(
                [rows[n] for n in names], [wts[n] for n in names],
                [residuals[n] for n in names], Hinv, D, raw=True,
            )  # fmt: skip
            for c, n in enumerate(names):
                if not v[c] > 0.0:
                    continue
                unit = v[c] * np.outer(S[:, c], S[:, c])
                x = float(a2[c] / v[c] - 1.0)  # chi2_1 - 1 without an offset
                if x > 0.0:
                    cov += x * unit
                nuisance.append(Nuisance(f"offset:{n}", x, CHI2_1_NULL_SD, unit[:3, :3].copy()))
    cal = None
    for n in names:
        Sigma = calibration_covariance(cameras[n])
        if Sigma is None:
            continue
        Jn, nrm = rows[n], lin[n][1]
        G = pixel_calibration_jacobian(cameras[n], tip_world)
        S = Hinv @ (wts[n] * (Jn.T @ nrm)) @ G  # (5, 10)
        part = S @ Sigma @ S.T
        cov += part
        cal = part if cal is None else cal + part
    if parts is not None and cal is not None:
        parts["calibration"] = 0.5 * (cal + cal.T)
    if parts is not None:
        parts["nuisance"] = tuple(nuisance)
    return 0.5 * (cov + cov.T)
