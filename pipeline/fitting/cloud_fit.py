"""The robust cloud fitter :func:`fit_links`: from a catheter point cloud to the rigid-link chain.

The thesis' linear fitting algorithm (§2.4.1, appendices .2.1, .2.4, .2.8) walks along the
cloud: the base origin from the first points, the points within one link length of the current
joint, a least-squares line through the joint, the next joint one link length along it, each
point used once. Published that way it has three systematic errors this fitter removes:

1. Its line is forced through the current joint and weighted by distance (.2.1), so it points
   at the centroid of the selected points, which lies on the outside of a bend: every joint
   drifts outward and the radius from joint triples is off by up to 10% (Tab. 3.1).
2. The first origin is the plain mean of the points within 1 mm of the lowest x (.2.8): it
   sits half a slab inside the body and moves with noise.
3. Joints are spaced by chord = L/n, so on a bent body the chain overshoots the tip, and the
   tip (the magnet, with its larger radius) is never located itself.

``method="robust"`` (default) keeps the algorithm's structure as a coarse march
(:mod:`pipeline.fitting.march`) and then measures the centerline itself
(:mod:`pipeline.fitting.centerline_fit`), joins the magnet (:mod:`pipeline.fitting.magnet`)
and places the joints on that centerline at equal arc length
(:func:`~pipeline.fitting.linkfit.linkfit_from_centerline`), so the rigid-link chain starts at
the base and ends at the tip. ``method="thesis"`` is the published algorithm
(:mod:`pipeline.fitting.thesis`).

Every step after the march is continuous in the points, so the joints move continuously with
the cloud (tests/fitting/test_stability.py): the ends come from smooth point densities
(:mod:`pipeline.fitting.ends`; the binned counts they replace sat on a carved cloud's grid, and a
one-ulp change of the cloud moved joints by up to 3 mm), the local fit weights every point at
its own arc length, the base and the magnet's centre are taper-weighted means, the magnet's
start an interpolated crossing and its face a continuous minimum. What is left discrete is the
coarse march (which points a step's ball holds) and the trimming (which points lie beyond the
limit); a one-voxel change of a carved cloud moves the joints by ~0.01 voxel typically, up to
~0.5 voxel on the simulated scenarios' bends of 100 deg and more.
"""

from __future__ import annotations

import numpy as np

from pipeline.config import FittingConfig
from pipeline.fitting.centerline_fit import (
    centerline_ends,
    end_offsets,
    final_centerline,
    onto_base,
    trimmed_arc_lengths,
)
from pipeline.fitting.geometry import check_T
from pipeline.fitting.linkfit import linkfit_from_centerline
from pipeline.fitting.magnet import join_magnet
from pipeline.fitting.march import base_origin, coarse_march
from pipeline.fitting.thesis import fit_links_thesis
from pipeline.types import Catheter, Cloud, LinkFit


def fit_links(
    cloud: Cloud | np.ndarray,
    config: FittingConfig | None = None,
    T_world_base: np.ndarray | None = None,
    catheter: Catheter | None = None,
) -> LinkFit:
    """Fit a rigid-link chain to a catheter cloud (world frame, m). Raises ValueError on bad input.

    Example::

        fit = fit_links(cloud, FittingConfig(n_links=7))
        fit.joints_world, fit.theta, fit.curvature_global_per_m, fit.tip_x_m
    """
    cfg = config or FittingConfig()
    T = check_T(T_world_base)
    P, voxel = points_of(cloud, cfg.min_points)
    if cfg.method == "thesis":
        return _thesis(P, cfg, T, catheter)
    # 1. Base origin from the first points (thesis .2.8, made noise-robust).
    base = base_origin(P, T, cfg)
    # 2. Coarse march: the thesis' structure, with an SVD line and trimming.
    chain = coarse_march(P, base, T, cfg, catheter)
    # 3. Centerline: arc-length coordinates, local quadratic regression, trimming; twice.
    arc = trimmed_arc_lengths(P, chain, voxel, cfg, catheter)
    # 4. Ends from the point count per unit arc length; final centerline between them.
    known_base = T[:3, 3] if cfg.base == "known" else None
    ends = centerline_ends(arc, P.shape[0], voxel, known_base, cfg, catheter)
    sk, Pk = arc.s[arc.keep], P[arc.keep]
    knots, C, D, h = final_centerline(sk, Pk, ends, cfg, catheter)
    # 4a. The ends' lateral offsets from their own points.
    C = end_offsets(sk, Pk, knots, C, D, ends, h, cfg.min_points)
    # 4a'. The base end onto step 1's base origin (or the known base), on a carved cloud
    # (a voxel size): a sparse one (ultrasound section centres) has no first millimetre to
    # average, and a bare array keeps the local fit's end.
    if voxel > 0 or cfg.base == "known":
        C = onto_base(knots, C, base, h)
    # 4b. The magnet, a rigid cylinder wider than the body, joined to the body's centerline.
    C = join_magnet(P, arc.s, arc.keep, knots, C, D, ends, cfg, catheter)
    # 5. Joints at equal arc length on the centerline.
    return linkfit_from_centerline(C, cfg, T, bandwidth_m=h)


def points_of(cloud: Cloud | np.ndarray, min_points: int) -> tuple[np.ndarray, float]:
    """The finite points (N, 3) of a cloud as float64 and its voxel (0 for a bare array);
    ValueError on a wrong shape or fewer than ``min_points``."""
    if isinstance(cloud, Cloud):
        P, voxel = np.asarray(cloud.points_world, dtype=np.float64), float(cloud.voxel_m)
    else:
        P, voxel = np.asarray(cloud, dtype=np.float64), 0.0
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"cloud points must have shape (N, 3), got {P.shape}")
    P = P[np.all(np.isfinite(P), axis=1)]
    if P.shape[0] < min_points:
        raise ValueError(
            f"cloud has {P.shape[0]} finite points, the fitter needs at least {min_points}"
        )
    return P, voxel


def _thesis(P: np.ndarray, cfg: FittingConfig, T: np.ndarray, catheter: Catheter | None):
    """``method="thesis"``: the published fitter, with the catheter's length unless the config
    gives one."""
    length = cfg.length_m if cfg.length_m is not None else (catheter.length_m if catheter else None)
    if length is None:
        raise ValueError("method='thesis' needs the catheter length (FittingConfig.length_m)")
    if cfg.n_links == "auto":
        raise ValueError("method='thesis' needs a fixed number of links")
    return fit_links_thesis(P, int(cfg.n_links), length, T)
