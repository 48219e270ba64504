"""Centerline refinement from the silhouettes: the body's axis triangulated from its outlines.

The carved cloud places the body only to its voxels (0.5 mm for a 2 mm body), and its slices
alias: the link fit's centerline wanders by 0.1-0.3 mm with a slowly varying pattern that no
smoothing removes, which is what limits the curvature of protocols A1-A3 (``cathtrack validate
vision``). The silhouettes are seven times finer (a pixel is ~0.07 mm at 300 mm with f ~ 4266
px) and the cameras are calibrated, so this module measures the axis in them, as
:mod:`pipeline.tip` does for the magnet:

* Under a pinhole camera the outline of a thin tube is a band about the image of its axis: the
  midpoint of the band's two edges, taken across the band, is the image of the axis to second
  order in r / depth (~1/300 here, so ~3 um). The midline needs neither the radius nor the
  obliquity of the tube, which the band's width depends on.
* The band's edges are the masks' "crack" points (:func:`pipeline.tip._cracks`): midpoints
  between adjacent pixels on either side of the boundary, unbiased on average. Each is given to
  the nearest centerline sample's image and measured across the image tangent there; a sample's
  midline offset (px) is the mean of its two sides, kept only where both sides have points and
  the band is as wide as the tube's image (a crossing or a touching branch widens it).
* One camera fixes a sample's axis point along one direction (its image normal, back-projected);
  two calibrated cameras fix it up to the tangent, which is held. The corrections of all samples
  are one weighted least-squares problem (Gauss-Newton on the projection, pixels as residuals)
  with a small penalty on the corrections' second differences: it bridges samples one camera
  sees end-on or not at all, and is too weak to bend a real shape (its scale is below a pixel
  over 3 mm).

Only the flexible body is refined (the magnet is wider and rigid: :mod:`pipeline.tip`); its
distal end is joined to the magnet's proximal cap, tangentially, when that pose is known. The
base (and the distal end of a catheter without a magnet) is moved along the body to its end
face: the outline of a disc, a half-ellipse whose offset from the disc's centre is known.

Measured: on exact renders the body comes within 3.5-8 um on average of the truth from starts
wandering 0.2 mm (tests/test_centerline.py); in ``cathtrack validate vision`` the 60 deg arc's
radius is within 0.07 % and the helix tip within 0.007 mm RMS.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.linalg.lapack import dpbsv as _dpbsv
from scipy.spatial import cKDTree

from calibration import Camera
from pipeline.centerline_kernels import (
    arc_nb,
    band_sums_nb,
    cameras_system_nb,
    centerline_system_nb,
    distance_to_polyline_nb,
    end_face_nb,
    hull_box_nb,
    midlines_nb,
    off_box_nb,
    outline_roi_nb,
    rim_pixels_f32_nb,
    unit_tangents_nb,
)
from pipeline.tip import _cracks, _rim_world
from pipeline.types import Catheter


@dataclass(frozen=True)
class CenterlineRefinement:
    """The body's centerline fitted to the silhouettes.

    ``centerline_world`` (K, 3) m, base first: the refined body followed by the magnet's axis
    (unchanged, or from ``magnet`` when given). ``rms_px`` per camera: RMS of the used samples'
    midline offsets after the fit; ``coverage`` per camera: fraction of body samples whose
    midline that camera measured; ``edge_noise_px`` per camera: the outline points' scatter
    about the band's edges (~0.25-0.3 px for a clean mask); ``shift_rms_m``: RMS move of the body samples.
    """

    centerline_world: np.ndarray
    rms_px: Mapping[str, float] = field(default_factory=dict)
    coverage: Mapping[str, float] = field(default_factory=dict)
    edge_noise_px: Mapping[str, float] = field(default_factory=dict)
    shift_rms_m: float = float("nan")
    iterations: int = 0


def _arc(C: np.ndarray) -> np.ndarray:
    """Arc length (n,) m along the polyline C (n, 3) (compiled: called every iteration)."""
    return arc_nb(np.ascontiguousarray(C, dtype=np.float64))


def _resample(C: np.ndarray, step: float) -> np.ndarray:
    s = _arc(C)
    n = max(4, int(np.ceil(s[-1] / step)) + 1)
    u = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(u, s, C[:, a]) for a in range(3)])


def _tangents(P: np.ndarray) -> np.ndarray:
    """Unit tangents (n, 3) of points (n, 3): np.gradient normalised, compiled."""
    return unit_tangents_nb(np.ascontiguousarray(P, dtype=np.float64))


def _outline(
    cam: Camera,
    mask: np.ndarray,
    P: np.ndarray,
    reach_px: float,
    magnet_rim_world: np.ndarray | None = None,
) -> np.ndarray:
    """The mask's crack points (N, 2) px within ``reach_px`` of the samples' image box, less
    those on or within 2 px of the magnet's image (``magnet_rim_world``: its cap rims,
    pipeline/tip.py), whose outline is not the body's band. Taken once per refinement."""
    # the ROI, the magnet's rim pixels and its hull's box compiled (why: ~20 small NumPy
    # calls a camera; pipeline/centerline_kernels.py, NumPy's arithmetic)
    H, W = mask.shape[:2]
    n_fin, x0, y0, x1, y1 = outline_roi_nb(
        np.ascontiguousarray(P, dtype=np.float64), cam.T_cam_world, cam.K, cam.dist,
        float(reach_px), H, W,
    )  # fmt: skip
    if n_fin == 0:
        return np.zeros((0, 2))
    cr = _cracks(mask, x0, y0, x1, y1)
    if magnet_rim_world is None or cr.shape[0] == 0:
        return cr
    rim, finite = rim_pixels_f32_nb(
        np.ascontiguousarray(magnet_rim_world, dtype=np.float64), cam.T_cam_world, cam.K,
        cam.dist,
    )  # fmt: skip
    if not finite:
        return cr
    hull = cv2.convexHull(rim).reshape(-1, 2)
    # the hull rasterised (1/16 px vertices) in its box (3 px margin) and grown by 2 px,
    # looked up at the cracks
    b0x, b0y, bw, bh, verts = hull_box_nb(hull, 3)
    box = np.zeros((bh, bw), dtype=np.uint8)
    cv2.fillConvexPoly(box, verts, 1, cv2.LINE_8, 4)
    box = cv2.dilate(box, _DISC_5)
    # the cracks whose pixel is not on it, in their order (compiled)
    return off_box_nb(cr, box, float(b0x), float(b0y))


_DISC_5 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))


def _midlines(
    cam: Camera, cr: np.ndarray, shape, P: np.ndarray, T: np.ndarray, r: float, gate: float
):
    """Per sample: the image normal's back-projection a (N, 3) (px per m), the midline offset
    d (N,) px and its weight w (N,) (0 where this camera does not measure the sample), from
    the outline's crack points ``cr`` (N, 2) of an image of ``shape``, and the outline's
    pooled scatter about the band's edges (px).

    The samples and their tangents are projected once (with the projection's forward
    differences); a crack point belongs to its nearest sample and is measured across that
    sample's image tangent (:func:`_band_sums`); a sample's midline is the mean of its two
    sides' offsets, kept where both sides have points and the band is as wide as the tube's
    image (a crossing or touching branch widens it). Its variance comes from the two sides'
    means with the edges' pooled scatter (~0.25-0.3 px for crack points of a clean mask, each
    within half a pixel of the edge), floored at ~0.1 px of model error. Compiled
    (pipeline/centerline_kernels.py ``midlines_nb``; the NumPy version is kept in the tests)."""
    a, d, w, edge_px = midlines_nb(
        cam.T_cam_world,
        cam.K,
        cam.dist,
        np.array(shape[:2], dtype=np.int64),
        np.ascontiguousarray(cr, dtype=np.float64),
        np.ascontiguousarray(P, dtype=np.float64),
        np.ascontiguousarray(T, dtype=np.float64),
        float(r),
        float(gate),
        1e-6,
    )
    return a, d, w, float(edge_px)


def refine_centerline(
    centerline_world: np.ndarray,
    masks: Mapping[str, np.ndarray],
    cameras: Mapping[str, Camera],
    catheter: Catheter,
    *,
    magnet: tuple[np.ndarray, np.ndarray] | None = None,
    step_m: float = 0.5e-3,
    iterations: int = 3,
    gate_px: tuple[float, ...] = (10.0, 4.0, 2.0),
    smooth_length_m: float = 0.25e-3,
    min_coverage: float = 0.5,
    refine_ends: bool = True,
    max_shift_m: float = 1e-3,
    max_rms_px: float = 1.0,
) -> CenterlineRefinement:
    """Refine a fitted centerline (K, 3) world m, base first, against the silhouettes.

    ``masks`` and ``cameras`` by camera name (the silhouettes the cloud was carved from);
    ``magnet``: the magnet's fitted pose ``(tip_world, direction_world)`` (pipeline/tip.py), to
    which the body's end is joined; without it the input's magnet part is kept.
    ``step_m``: spacing of the refined samples. ``gate_px``: outline points farther than this
    from the expected band edge are ignored, one value per iteration (the last repeats).
    ``smooth_length_m``: the shape's second differences are weighed so that over this length
    they cost as much as a sample's midlines (it bridges samples no camera measures, and a
    circle's second differences are constant, so it does not bend a bend).
    ``refine_ends``: move the base (and a magnet-less distal end) along the body to its end
    face in the silhouettes, where the silhouette ends there (a body that continues into a
    sheath keeps the start's). ``max_shift_m``, ``max_rms_px``: a refinement that moved the
    body further than this (RMS) from its start, or whose midlines still misfit a camera by
    more, is refused; both gates are for a clean mask's outline noise (0.3 px) and grow in
    proportion to the noise measured in this frame (``edge_noise_px``).

    Raises ``ValueError`` when fewer than two cameras measure at least ``min_coverage`` of
    the body's samples, or a refinement is refused.
    """
    C = np.asarray(centerline_world, dtype=np.float64)
    if C.ndim != 2 or C.shape[1] != 3 or C.shape[0] < 4 or not np.all(np.isfinite(C)):
        raise ValueError(f"refine_centerline: need a finite (K >= 4, 3) centerline; got {C.shape}")
    names = [n for n in cameras if n in masks]
    if len(names) < 2:
        raise ValueError(f"refine_centerline needs two cameras' silhouettes; got {list(masks)}")
    s = _arc(C)
    Lm = float(catheter.magnet_length_m)
    s_body = s[-1] - Lm
    if magnet is not None:
        t_m, u_m = (np.asarray(v, dtype=np.float64) for v in magnet)
        m_prox = t_m - Lm * u_m
    body = C[s <= s_body + 1e-12]
    if magnet is not None:
        # the body ends where the start passes the magnet's proximal cap: a start whose length
        # is off (a wavy carved centerline is too long) would otherwise end inside the magnet
        body = C[: int(np.argmin(np.linalg.norm(C - m_prox, axis=1))) + 1]
    if body.shape[0] < 4:
        raise ValueError("refine_centerline: the body is shorter than 4 samples")
    rim_world = None
    if magnet is not None:
        rim_world = _rim_world(t_m, u_m, float(catheter.magnet_radius_m), Lm)
    P0 = _resample(body, step_m)
    P = P0.copy()
    # the outline once: its points within reach of the start (the body's half-width, the
    # widest gate and ~0.5 mm of motion)
    outline, shape = {}, {}
    for name in names:
        cam, mask = cameras[name], np.asarray(masks[name], bool)
        f_px = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
        z_min = float(np.min(cam.to_camera(P0)[:, 2]))
        reach = f_px * (catheter.body_radius_m + 0.5e-3) / max(z_min, 1e-9) + max(gate_px)
        outline[name] = _outline(cam, mask, P0, reach, rim_world)
        shape[name] = mask.shape
    # the cameras stacked for the compiled iteration, their outlines end to end
    cams = (
        np.stack([cameras[k].T_cam_world for k in names]),
        np.stack([cameras[k].K for k in names]),
        np.stack([cameras[k].dist for k in names]),
        np.array([shape[k][:2] for k in names], dtype=np.int64),
        np.ascontiguousarray(np.concatenate([outline[k] for k in names]), dtype=np.float64),
        np.concatenate([[0], np.cumsum([outline[k].shape[0] for k in names])]).astype(np.int64),
    )
    n = P.shape[0]
    r = float(catheter.body_radius_m)
    centres = {name: cameras[name].center_world for name in names}  # once (each inverts a pose)
    stats: dict[str, tuple[float, float, float]] = {}
    it = 0
    ends = [(0, 1.0)] + ([(n - 1, -1.0)] if Lm <= 0 else [])
    for it in range(1, iterations + 1):
        gate = gate_px[min(it - 1, len(gate_px) - 1)]
        if refine_ends and it > 1:
            # the free ends along the body, to their end faces' outline: the base, and the
            # distal end of a catheter without a magnet (a magnet's end is the magnet's); the
            # solve that follows places them across the body from their neighbours
            moved_any = False
            for k, sgn in ends:
                moved = _end_moved(cameras, outline, P, k, sgn, r, step_m, centres)
                if moved is not None:
                    P[k], moved_any = moved, True
            if moved_any:  # even spacing again, or the smoothing would pull the ends back
                s_p = _arc(P)
                u = np.linspace(0.0, s_p[-1], n)
                P = np.column_stack([np.interp(u, s_p, P[:, a]) for a in range(3)])
        T = _tangents(P)
        # normal equations of the 3n corrections, assembled as (n, 3, 3) blocks plus the band:
        # each camera's midlines (:func:`_midlines`), A += w a a^T, b += w d a (the axis'
        # image is d px along the normal: a . dx = d), all cameras in one compiled call
        A, b, share, rms, edge = cameras_system_nb(*cams, P, T, r, float(gate), 1e-6)
        cover = {}
        for c, name in enumerate(names):
            cover[name] = float(share[c])
            stats[name] = (float(rms[c]), cover[name], float(edge[c]))
        if sum(c >= min_coverage for c in cover.values()) < 2:
            raise ValueError(
                "refine_centerline: the silhouettes show too little of the body "
                + ", ".join(f"{k} {100 * v:.0f}%" for k, v in cover.items())
                + f" (need {100 * min_coverage:.0f}% in two cameras)"
            )
        # the scale wt (the median of the blocks' largest eigenvalues); a weak hold along the
        # tangents (the band does not observe it; the ends' constraints may stretch the
        # body); the base where it is along the body (the start's, or its end face's; across
        # the body it follows its neighbours), its direction a 3 mm chord, as a wandering
        # start's local tangent would pin a lateral error in place; the body's end at the
        # magnet's proximal cap centre and along its axis (bonded: the tangent is
        # continuous); the penalty on the shape's second differences (not the corrections'):
        # a circle's are constant, so its fourth differences, which the penalty's gradient
        # is, vanish and a constant-curvature stretch is not biased; where no camera
        # measures, the body is continued as the cubic that joins its measured neighbours.
        # Compiled (pipeline/centerline_kernels.py), the normal matrix in banded form.
        ab, b, _ = centerline_system_nb(
            P,
            T,
            A,
            b,
            min(n - 1, round(3e-3 / step_m)),
            magnet is not None,
            m_prox if magnet is not None else np.zeros(3),
            u_m if magnet is not None else np.zeros(3),
            (smooth_length_m / step_m) ** 4,
            8,
        )
        # LAPACK's banded Cholesky solve, as scipy.linalg.solveh_banded calls it (without its
        # checks of the input, ~0.1 ms a call)
        _, dx, info = _dpbsv(ab, b.reshape(-1), lower=0)
        if info > 0:
            raise np.linalg.LinAlgError(
                f"refine_centerline: the normal matrix is not positive definite ({info})"
            )
        dx = dx.reshape(n, 3)
        P = P + dx
        if not refine_ends and np.sqrt(np.mean(np.sum(dx**2, axis=1))) < 1e-6:
            break
    # the body's end joins the magnet's proximal cap (its pose from the silhouettes) or the
    # input's magnet part
    if magnet is not None:
        tail = m_prox + np.outer(np.linspace(0.0, Lm, max(2, int(np.ceil(Lm / step_m)) + 1)), u_m)
    else:
        tail = C[s > s_body + 1e-12]
    out = np.vstack([P, tail])
    shift = float(np.sqrt(np.mean(_distance_to_polyline(P, P0) ** 2)))
    # the gates follow the outline's noise in this frame: a clean mask's crack points scatter
    # ~0.25-0.3 px about the band's edges (_CLEAN_EDGE_NOISE_PX), a noisy segmentation's more,
    # and its midlines and its start (the carved cloud) wander in proportion
    scale = {
        k: max(1.0, v[2] / _CLEAN_EDGE_NOISE_PX) if np.isfinite(v[2]) else 1.0
        for k, v in stats.items()
    }
    shift_gate = max_shift_m * max(scale.values())
    worst = max(
        stats,
        key=lambda k: stats[k][0] / (max_rms_px * scale[k]) if np.isfinite(stats[k][0]) else -1.0,
    )
    # a start within the carved cloud's ~0.3 mm moves by that much; a body that went further,
    # or whose midlines still misfit by a pixel, followed some other outline
    if shift > shift_gate:
        raise ValueError(
            f"refine_centerline: the body moved {1e3 * shift:.2f} mm RMS from its start "
            f"(> {1e3 * shift_gate:.2g} mm): the silhouettes' band is not the fitted body's"
        )
    gate = max_rms_px * scale[worst]
    if stats[worst][0] > gate:
        raise ValueError(
            f"refine_centerline: camera {worst!r}: the midlines misfit by "
            f"{stats[worst][0]:.2f} px RMS (> {gate:.2g} px at outline noise "
            f"{stats[worst][2]:.2f} px)"
        )
    return CenterlineRefinement(
        centerline_world=out,
        rms_px={k: v[0] for k, v in stats.items()},
        coverage={k: v[1] for k, v in stats.items()},
        edge_noise_px={k: v[2] for k, v in stats.items()},
        shift_rms_m=shift,
        iterations=it,
    )


# the scatter of a clean mask's crack points about the band's edges (0.25-0.3 px measured):
# the outline noise at which the gates are max_rms_px and max_shift_m
_CLEAN_EDGE_NOISE_PX = 0.3


def _distance_to_polyline(X: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Distance (m) of points X (N, 3) to the polyline C (M, 3) (compiled: the NumPy version
    built N x M x 3 temporaries)."""
    return distance_to_polyline_nb(
        np.ascontiguousarray(X, dtype=np.float64), np.ascontiguousarray(C, dtype=np.float64)
    )


def _end_moved(cameras, outline, P, k, sgn, r, step_m, centres=None) -> np.ndarray | None:
    """The body's end sample ``k`` (``sgn`` +1 at the base, -1 at the distal end) moved along
    the body to its end face's outline in the cameras (None where no camera shows an end
    face, e.g. a body that continues into a sheath).

    The end face is a disc of the body's radius; its image is an ellipse of semi-axes w (the
    band's half-width) across and b = w |t . ray| along the image tangent, and only its outer
    half is outline. The crack points within 0.6 w of the axis lie on that half-ellipse at
    0.8 b to b beyond the disc's centre (0.93 b on average), which is subtracted.
    ``centres``: the cameras' centres (world m) by name, if already at hand.
    """
    if centres is None:
        centres = {name: cameras[name].center_world for name in outline}
    m = min(P.shape[0] - 1, max(1, round(2e-3 / step_m)))
    inward = (P[m] - P[0]) if sgn > 0 else (P[-1 - m] - P[-1])
    inward = inward / np.linalg.norm(inward)
    num, den = 0.0, 0.0
    for name, cr in outline.items():
        cam = cameras[name]
        if cr.shape[0] == 0:
            continue
        # the end face's outline points near the axis, within ~1.5 mm of the start's end,
        # measured along the body's image outward (compiled: pipeline/centerline_kernels.py)
        e, wt = end_face_nb(
            cr, P[k].copy(), inward, cam.T_cam_world, cam.K, cam.dist,
            centres[name], float(r), 1e-6,
        )  # fmt: skip
        if wt > 0:
            # the cameras' weighted mean, summed in np.average's order (why not np.average:
            # ~10 us for two numbers)
            num += e * wt
            den += wt
    if den == 0.0:
        return None
    # positive: the end lies beyond the sample, outward (against ``inward``)
    return P[k] - float(num / den) * inward


def _band_sums_numpy(cr, uv, tau, half_px, ok, gate, slab, reach):
    """Reference of :func:`_band_sums` (cKDTree and NumPy), kept for the tests."""
    n_s = uv.shape[0]
    nrm = np.column_stack([-tau[:, 1], tau[:, 0]])
    idx_ok = np.flatnonzero(ok)
    dist, j = cKDTree(uv[idx_ok]).query(cr, distance_upper_bound=reach)
    sel = np.isfinite(dist)
    cr, j = cr[sel], idx_ok[j[sel]]
    rel = cr - uv[j]
    along = np.einsum("ij,ij->i", rel, tau[j])
    off = np.einsum("ij,ij->i", rel, nrm[j])
    keep = (np.abs(along) <= slab) & (np.abs(np.abs(off) - half_px[j]) <= gate) & (j != 0)
    j, off = j[keep], off[keep]
    plus = off > 0
    return (
        np.bincount(j[plus], minlength=n_s),
        np.bincount(j[~plus], minlength=n_s),
        np.bincount(j[plus], weights=off[plus], minlength=n_s),
        np.bincount(j[~plus], weights=off[~plus], minlength=n_s),
        np.bincount(j[plus], weights=off[plus] ** 2, minlength=n_s),
        np.bincount(j[~plus], weights=off[~plus] ** 2, minlength=n_s),
    )


# the compiled band sums (pipeline/centerline_kernels.py); the NumPy version above is the reference
_band_sums = band_sums_nb
