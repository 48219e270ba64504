"""One consistent magnet for views that disagree, and a start for it from the images alone.

Part of :mod:`pipeline.tip` (issue 13, item 6).

**Views that disagree.** A calibration error moves each camera's image of the magnet rigidly
over its few millimetres (``pixel_calibration_jacobian``: ~1-2 px for a good calibration),
and two such moves are in general not the image of one 3-D motion: no pose of the one magnet
fits both outlines. The joint fit then bends the pose (its axis and length) to share the
misfit, which costs the tip several times what the error does to a point (0.45-0.55 mm
against a perfect method's 0.11-0.17 mm on ``validate imaging``'s per-frame calibration
draws) and leaves a shape misfit (0.65-0.85 px) that the outline gate refuses. Here each
view's image gets its own shift ``b_c`` (px), a nuisance with the prior the rig states for it
(``G_c Sigma_c G_c^T``: the calibration covariance through the pixel's Jacobian at the tip;
where the rig states none, the shift the view's residuals showed, as measured in the frame).
The pose is then the one magnet whose outline fits both views' shapes, placed where the
views' shifts are least unlikely: with equal priors, the tip that each view's own image of
it triangulates to (the perfect method of item 6). ``|b_c|`` is the view's disagreement in
pixels.

**A start from the images.** The carved cloud's track can leave the body where it runs along
the cameras' epipolar planes (the two views' hull is then a slab of ghost volume, and the
track follows whichever side a voxel tips it to: 4-12 mm off in a few of the draws): the
link fit's magnet is then too far off for the outline fit to capture. The magnet is the
only part of the catheter as wide as its diameter, so its image's core (the mask's pixels
farther than halfway between the body's and the magnet's image radius from the mask's edge)
is found in each view on its own; the cores' centroids are the images of the magnet's centre
(the outline of a cylinder is symmetric about it to first order), triangulated.
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

from pipeline.refine_kernels import camera_rows_nb, rim_image_nb, rim_world_nb


def refit_with_view_shifts(
    x: np.ndarray,
    u0: np.ndarray,
    e1: np.ndarray,
    e2: np.ndarray,
    r_scaled: float,
    length: float,
    steps: np.ndarray,
    h_world_m: float,
    cameras,
    names: list[str],
    pts: Mapping[str, np.ndarray],
    gate_px: float,
    prior_cov_px2: Mapping[str, np.ndarray],
    cos_phi: np.ndarray,
    sin_phi: np.ndarray,
    n_rim: int,
    point_variance,
    min_points: int,
    iterations: int = 12,
):
    """Gauss-Newton on the pose ``x`` (5: tip m, two tilts) and one image shift per view
    (px) with its prior covariance ``prior_cov_px2`` (2, 2) (module docstring), from the
    joint fit's pose, at the last gate ``gate_px`` on each view's outline points ``pts``.
    Each view's points weighted by 1 / their variance x correlation time
    (``point_variance``, re-estimated in the first two iterations, as the joint fit does).
    Returns (x, shifts by view (2,) px, residuals by view, rows by view as pipeline/tip.py's
    ``lin``, iterations, converged). Raises ValueError as the joint fit."""
    k = len(names)
    b = {n: np.zeros(2) for n in names}
    Sinv = {n: np.linalg.inv(np.asarray(prior_cov_px2[n], np.float64)) for n in names}
    weight = dict.fromkeys(names, 1.0)
    last: dict[str, np.ndarray] = {}
    lin: dict[str, tuple] = {}
    # tilt columns scaled to metres at the magnet's length (as the joint fit), shifts in px
    D = np.concatenate([[1.0, 1.0, 1.0, 1.0 / length, 1.0 / length], np.ones(2 * k)])
    converged, it = False, 0
    for it in range(1, iterations + 1):
        rim, Jw, axis_ends, _, _ = rim_world_nb(
            x, u0, e1, e2, r_scaled, length, cos_phi, sin_phi, steps
        )
        rows, rhs = [], []
        for c, n in enumerate(names):
            cam = cameras[n]
            uv, Juv, a_img = rim_image_nb(
                rim, Jw, axis_ends, cam.T_cam_world, cam.K, cam.dist, h_world_m
            )
            # the view's image of the magnet moved by its shift (its calibration's error)
            uv = uv + b[n]
            a_img = a_img + b[n]
            hidx = cv2.convexHull(uv.astype(np.float32), returnPoints=False)[:, 0]
            d, nrm, Jn, along, P_kept, _ = camera_rows_nb(
                pts[n], uv, hidx.astype(np.int64), Juv, a_img, float(gate_px), n_rim
            )
            if d.size < min_points:
                raise ValueError(
                    f"refine_tip: camera {n!r}: {int(d.size)} outline points within "
                    f"{gate_px:g} px of the predicted magnet (need {min_points})"
                )
            last[n] = d
            lin[n] = (Jn, nrm, along, P_kept)
            if it <= 2:
                weight[n] = 1.0 / point_variance(d[along])
            J = np.zeros((d.size, 5 + 2 * k))
            J[:, :5] = Jn
            # d = n . (p - q): the hull moved by b moves q by b, so dd/db = -n
            J[:, 5 + 2 * c : 7 + 2 * c] = -nrm
            sw = np.sqrt(weight[n])
            rows.append(sw * J)
            rhs.append(sw * d)
        JD = np.vstack(rows) * D
        f0 = np.concatenate(rhs)
        A = JD.T @ JD
        g = JD.T @ f0
        for c, n in enumerate(names):
            sl = slice(5 + 2 * c, 7 + 2 * c)
            A[sl, sl] += Sinv[n]  # D is 1 on the shifts
            g[sl] += Sinv[n] @ b[n]
        try:
            delta = D * np.linalg.solve(A, -g)
        except np.linalg.LinAlgError as exc:
            raise ValueError(
                "refine_tip: the outline points do not determine the magnet's pose"
            ) from exc
        x = x + delta[:5]
        for c, n in enumerate(names):
            b[n] = b[n] + delta[5 + 2 * c : 7 + 2 * c]
        step_m = max(np.linalg.norm(delta[:3]), np.linalg.norm(delta[3:5]) * length)
        step_px = float(np.max(np.abs(delta[5:]))) if k else 0.0
        if it >= 2 and step_m < 2e-6 and step_px < 0.03:
            converged = True
            break
    return x, b, last, lin, it, converged


def shift_prior_px2(cam, tip_world: np.ndarray, measured_px: float) -> np.ndarray:
    """The prior covariance (2, 2) px^2 of a view's image shift at the tip: the rig's stated
    calibration covariance through the pixel's Jacobian, or, where the rig states none, the
    disagreement the view's residuals showed in this frame (``measured_px``, isotropic)."""
    from pipeline.uncertainty import calibration_covariance, pixel_calibration_jacobian

    Sigma = calibration_covariance(cam)
    if Sigma is not None:
        G = pixel_calibration_jacobian(cam, tip_world)
        S = G @ Sigma @ G.T
        # a floor of 0.05 px: a rig that states (near) zero still leaves the outline's
        # own offsets, and the solve needs a positive definite prior
        return 0.5 * (S + S.T) + (0.05**2) * np.eye(2)
    return max(float(measured_px), 0.05) ** 2 * np.eye(2)


def triangulate_px(cameras, uv: Mapping[str, np.ndarray], iterations: int = 4) -> np.ndarray:
    """The world point (3,) m whose projections best fit ``uv`` (2,) px by camera name: the
    rays' closest point (pinhole, distortion left out), then Gauss-Newton on the projections
    (with distortion)."""
    A = np.zeros((3, 3))
    rhs = np.zeros(3)
    for n, p in uv.items():
        cam = cameras[n]
        R = cam.T_cam_world[:3, :3]
        t = cam.T_cam_world[:3, 3]
        d = R.T @ np.linalg.solve(cam.K, np.array([p[0], p[1], 1.0]))
        d /= np.linalg.norm(d)
        P = np.eye(3) - np.outer(d, d)
        A += P
        rhs += P @ (-R.T @ t)
    x = np.linalg.solve(A, rhs)
    h = 1e-6
    for _ in range(iterations):
        rows, res = [], []
        for n, p in uv.items():
            pr = cameras[n].project(np.vstack([x, x + h * np.eye(3)]))
            rows.append(((pr[1:] - pr[0]) / h).T)
            res.append(pr[0] - p)
        J, r = np.vstack(rows), np.concatenate(res)
        x = x - np.linalg.solve(J.T @ J, J.T @ r)
    return x


def magnet_centre_from_images(
    masks: Mapping[str, np.ndarray], cameras, catheter, near_world: np.ndarray
) -> np.ndarray:
    """The magnet's centre (3,) m triangulated from the centroids of its image's core in
    every view (module docstring). ``near_world``: a point near the catheter's distal end
    (the link fit's tip), for the images' scale (the magnet's and the body's image radius).
    Raises ValueError where a view shows no core (the magnet end-on to a camera shows one
    still: a disc; a mask that is all body does not)."""
    names = [n for n in cameras if n in masks]
    if len(names) < 2:
        raise ValueError("the magnet from the images needs two views")
    uv = {}
    for n in names:
        cam = cameras[n]
        m = np.asarray(masks[n])
        # the mask's bounding box (OpenCV's: ~0.6 ms, np.nonzero ~19 ms on a full frame)
        u8 = (
            m.view(np.uint8)
            if m.dtype == np.bool_ and m.flags.c_contiguous
            else (m != 0).astype(np.uint8)
        )
        bx, by, bw, bh = cv2.boundingRect(u8)
        if bw == 0 or bh == 0:
            raise ValueError(f"the magnet from the images: camera {n!r}'s mask is empty")
        z = float(cam.to_camera(np.asarray(near_world, np.float64)[None])[0, 2])
        if not z > 0:
            raise ValueError(f"the magnet from the images: camera {n!r} is behind the tip")
        f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
        r_body, r_mag = f * catheter.body_radius_m / z, f * catheter.magnet_radius_m / z
        # the mask's box (a margin: the distance transform measures to the box's edge too),
        # in blocks of q x q pixels (a quarter of the body's image radius: the start needs
        # a fraction of a millimetre, and the full-resolution transform of a bent catheter's
        # box cost ~25 ms)
        q = max(1, int(r_body // 4))
        x0, y0 = max(bx - q, 0), max(by - q, 0)
        x1, y1 = min(bx + bw + 2 * q, m.shape[1]), min(by + bh + 2 * q, m.shape[0])
        x1, y1 = x0 + (x1 - x0) // q * q, y0 + (y1 - y0) // q * q
        box = np.ascontiguousarray(u8[y0:y1, x0:x1]) * np.uint8(255)
        if q > 1:  # a block is in the mask when most of it is (INTER_AREA: the block mean)
            box = cv2.resize(box, ((x1 - x0) // q, (y1 - y0) // q), interpolation=cv2.INTER_AREA)
        box = (box > 127).astype(np.uint8)
        dt = cv2.distanceTransform(box, cv2.DIST_L2, 5)
        core = (dt > 0.5 * (r_body + r_mag) / q).astype(np.uint8)
        k, _, stats, centroids = cv2.connectedComponentsWithStats(core)
        if k < 2:
            raise ValueError(
                f"the magnet from the images: camera {n!r} shows nothing as wide as the magnet"
            )
        j = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
        # a block's centre is at q (i + 1/2) - 1/2 in pixels
        uv[n] = q * (centroids[j] + 0.5) - 0.5 + np.array([x0, y0], np.float64)
    return triangulate_px(cameras, uv)


def _body_exits(mask: np.ndarray, centre_px: np.ndarray, radius_px: float) -> list[np.ndarray]:
    """Unit image directions (2,) from the magnet's image centre to where the mask crosses a
    circle of ``radius_px`` about it (beyond the magnet's image only the body is there; one
    direction per run of mask pixels round the circle, at its middle)."""
    ang = np.linspace(0.0, 2.0 * np.pi, 720, endpoint=False)
    x = np.rint(centre_px[0] + radius_px * np.cos(ang)).astype(int)
    y = np.rint(centre_px[1] + radius_px * np.sin(ang)).astype(int)
    H, W = mask.shape[:2]
    inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    on = np.zeros(ang.size, dtype=bool)
    on[inside] = np.asarray(mask)[y[inside], x[inside]]
    if not on.any() or on.all():
        return []
    # runs round the circle, started after an off sample so that none wraps
    k0 = int(np.flatnonzero(~on)[0])
    on, ang = np.roll(on, -k0), np.roll(ang, -k0)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    out = []
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        # the run's middle angle (unwrapped: a run may straddle 0 after the roll)
        mid = float(np.mean(np.unwrap(ang[a:b])))
        out.append(np.array([np.cos(mid), np.sin(mid)]))
    return out


def _plane_normal(cam, centre_world: np.ndarray, direction_px: np.ndarray) -> np.ndarray:
    """The world normal (3,) of the plane through the camera's centre that holds the image
    line through the centre's image along ``direction_px``."""
    c = cam.project(np.asarray(centre_world, np.float64)[None])[0]
    R = cam.T_cam_world[:3, :3]
    rays = [
        R.T @ np.linalg.solve(cam.K, np.array([p[0], p[1], 1.0]))
        for p in (c, c + 20.0 * direction_px)
    ]
    n = np.cross(rays[0], rays[1])
    return n / np.linalg.norm(n)


def magnet_axis_candidates(
    masks: Mapping[str, np.ndarray], cameras, catheter, centre_world: np.ndarray
) -> list[np.ndarray]:
    """Unit axes (3,) (body to tip) the magnet may have about its centre: in each view the
    body leaves the magnet's image at its proximal cap, so the image of the axis points from
    where the mask crosses a circle just outside the magnet's image to its centre; two views'
    image axes are two planes, which meet in the 3-D axis. One candidate per pair of
    crossings (a body that bends back near the magnet crosses the circle twice)."""
    names = [n for n in cameras if n in masks]
    exits = {}
    for n in names:
        cam = cameras[n]
        z = float(cam.to_camera(np.asarray(centre_world, np.float64)[None])[0, 2])
        f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
        # the magnet's image reaches hypot(r, L / 2) from its centre; 1.3 of it is past it
        rho = (
            1.3 * f * float(np.hypot(catheter.magnet_radius_m, 0.5 * catheter.magnet_length_m)) / z
        )
        c = cam.project(np.asarray(centre_world, np.float64)[None])[0]
        exits[n] = _body_exits(masks[n], c, rho)
    out: list[np.ndarray] = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            for da in exits[a]:
                for db in exits[b]:
                    na = _plane_normal(cameras[a], centre_world, da)
                    nb = _plane_normal(cameras[b], centre_world, db)
                    u = np.cross(na, nb)
                    if np.linalg.norm(u) < 0.05:  # the planes (nearly) coincide: no axis
                        continue
                    u /= np.linalg.norm(u)
                    # body to tip: the centre's image moves away from the body's exit
                    p = cameras[a].project(np.vstack([centre_world, centre_world + 1e-3 * u]))
                    if (p[1] - p[0]) @ da > 0:
                        u = -u
                    out.append(u)
    return out


def tip_from_images(masks, cameras, catheter, fit, refine) -> object:
    """The magnet's pose fitted from a start found in the images alone (module docstring):
    its centre triangulated from the cores of its images, its axis each candidate of
    :func:`magnet_axis_candidates` (and the link fit's last link), each refined by
    ``refine(start_fit)`` (pipeline/tip.py ``refine_tip``) in that order; the first that
    passes its gates. Raises ValueError (the last refinement's reason) if none does."""
    from pipeline.fitting import linkfit_from_joints

    c = magnet_centre_from_images(masks, cameras, catheter, np.asarray(fit.tip_world))
    axes = magnet_axis_candidates(masks, cameras, catheter, c)
    u_fit = np.asarray(fit.directions_world[-1], np.float64)
    axes.append(u_fit / np.linalg.norm(u_fit))
    half = 0.5 * float(catheter.magnet_length_m)
    why = "no axis to start from"
    for u in axes:
        start = linkfit_from_joints(np.stack([c - half * u, c + half * u]))
        try:
            # the first that passes the gates: each refinement costs ~6 ms
            return refine(start)
        except ValueError as e:
            why = str(e)
    raise ValueError(why)


__all__ = [
    "magnet_axis_candidates",
    "magnet_centre_from_images",
    "refit_with_view_shifts",
    "shift_prior_px2",
    "tip_from_images",
]
