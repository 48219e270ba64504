"""Imaging conditions of geometry: calibration error and other rigs (issue 13, item 1).

Part of :mod:`pipeline.simulate.imaging` (which re-exports these names): the rig the images
are rendered through, and the rig the recording claims.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from calibration import Camera, Rig


def _rotvec_matrix(w: np.ndarray) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.asarray(w, np.float64).reshape(3, 1))
    return R


@dataclass(frozen=True)
class CalibrationError:
    """Track with a rig perturbed as a real calibration leaves it; images from the true rig.

    Per camera, ten parameters are drawn from a zero-mean Gaussian (:meth:`covariance`):
    relative focal errors of fx and fy (``sigma_focal_rel``, 0.1 %; correlated by
    ``corr_fx_fy``, since a calibration pins the aspect ratio far better than the scale),
    principal point (``sigma_pp_px``, 0.5 px), a rotation vector (``sigma_rot_deg``, 0.02 deg
    per axis) and a translation (``sigma_trans_m``, 0.05 mm per axis), both in the camera frame:
    ``T'_cam_world = [R(w) | dt] T_cam_world``. These are the 1-sigma figures of a good
    ChArUco calibration at this scale (issue 13). The recording's rig.yaml is the perturbed rig.
    """

    name: ClassVar[str] = "calibration-error"
    sigma_focal_rel: float = 1e-3
    sigma_pp_px: float = 0.5
    sigma_rot_deg: float = 0.02
    sigma_trans_m: float = 5e-5
    corr_fx_fy: float = 0.9
    seed: int = 0

    def covariance(self) -> np.ndarray:
        """Covariance (10 x 10) of [dfx/fx, dfy/fy, dcx, dcy, w(3) rad, dt(3) m]."""
        s = np.array(
            [self.sigma_focal_rel] * 2
            + [self.sigma_pp_px] * 2
            + [math.radians(self.sigma_rot_deg)] * 3
            + [self.sigma_trans_m] * 3
        )
        C = np.diag(s * s)
        C[0, 1] = C[1, 0] = self.corr_fx_fy * s[0] * s[1]
        return C

    def draw(self, rng: np.random.Generator) -> np.ndarray:
        return rng.multivariate_normal(np.zeros(10), self.covariance())

    @staticmethod
    def perturb_camera(camera: Camera, p: np.ndarray) -> Camera:
        K = camera.K.copy()
        K[0, 0] *= 1 + p[0]
        K[1, 1] *= 1 + p[1]
        K[0, 2] += p[2]
        K[1, 2] += p[3]
        D = np.eye(4)
        D[:3, :3] = _rotvec_matrix(p[4:7])
        D[:3, 3] = p[7:10]
        return Camera(camera.name, K, camera.dist, D @ camera.T_cam_world, camera.image_size)

    @staticmethod
    def parameters(true: Camera, perturbed: Camera) -> np.ndarray:
        """The ten parameters that turn ``true`` into ``perturbed`` (inverse of perturb)."""
        D = perturbed.T_cam_world @ true.T_world_cam
        w, _ = cv2.Rodrigues(D[:3, :3])
        return np.concatenate(
            [
                [perturbed.K[0, 0] / true.K[0, 0] - 1, perturbed.K[1, 1] / true.K[1, 1] - 1],
                [perturbed.K[0, 2] - true.K[0, 2], perturbed.K[1, 2] - true.K[1, 2]],
                w.ravel(),
                D[:3, 3],
            ]
        )

    def perturb(self, rig: Rig, rng: np.random.Generator | None = None) -> Rig:
        """The rig as its calibration left it, carrying that calibration's 1-sigma figures
        (as ``cathtrack calibrate`` writes them), so that the tracker can account for them."""
        from dataclasses import replace

        rng = rng or np.random.default_rng(self.seed)
        cams = {n: self.perturb_camera(c, self.draw(rng)) for n, c in rig.cameras.items()}
        f = float(np.mean([c.K[0, 0] for c in cams.values()]))
        sigmas = {
            "sigma_f_px": self.sigma_focal_rel * f,
            "sigma_c_px": self.sigma_pp_px,
            "sigma_rot_rad": math.radians(self.sigma_rot_deg),
            "sigma_t_m": self.sigma_trans_m,
        }
        cams = {n: replace(c, **sigmas) for n, c in cams.items()}
        prov = dict(rig.provenance)
        prov["perturbed"] = f"calibration error drawn from {self!r}"
        return Rig(cams, prov)


def look_at(
    name: str,
    centre_world,
    target_world,
    image_size: tuple[int, int],
    f_px: float,
    dist,
    x_hint_world=(1.0, 0.0, 0.0),
) -> Camera:
    """A camera at ``centre_world`` looking at ``target_world``; its x axis is the image-plane
    direction closest to ``x_hint_world`` (OpenCV: x right, y down, z forward)."""
    c, t = np.asarray(centre_world, float), np.asarray(target_world, float)
    z = (t - c) / np.linalg.norm(t - c)
    x = np.asarray(x_hint_world, float) - (np.asarray(x_hint_world, float) @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ c
    W, H = image_size
    K = [[f_px, 0.0, (W - 1) / 2], [0.0, f_px, (H - 1) / 2], [0.0, 0.0, 1.0]]
    return Camera(name, K, dist, T, image_size)


@dataclass(frozen=True)
class OtherRig:
    """Another rig: 1280 x 1024 cameras, fx = ``f_px`` (~3000 px: a 1/1.8" sensor behind a
    16 mm lens), the top camera ``top_tilt_deg`` off vertical, the side camera
    ``side_elevation_deg`` above horizontal, both ``distance_m`` from the workspace point
    ``target_m``, with other (stronger, partly pincushion) distortion. Built in the rig file's
    format (:meth:`rig`)."""

    name: ClassVar[str] = "other-rig"
    width: int = 1280
    height: int = 1024
    f_px: float = 3000.0
    top_tilt_deg: float = 10.0
    side_elevation_deg: float = 25.0
    distance_m: float = 0.30
    target_m: tuple[float, float, float] = (0.022, 0.004, 0.012)
    top_dist: tuple[float, ...] = (-0.15, 0.25, 0.0006, -0.0005, 0.0)
    side_dist: tuple[float, ...] = (0.06, -0.12, -0.0004, 0.0003, 0.0)

    def rig(self) -> Rig:
        t = np.asarray(self.target_m)
        a, e = math.radians(self.top_tilt_deg), math.radians(self.side_elevation_deg)
        size = (self.width, self.height)
        top = look_at(
            "top", t + self.distance_m * np.array([0, -math.sin(a), math.cos(a)]), t, size,
            self.f_px, self.top_dist,
        )  # fmt: skip
        side = look_at(
            "side", t + self.distance_m * np.array([0, -math.cos(e), math.sin(e)]), t, size,
            self.f_px, self.side_dist,
        )  # fmt: skip
        prov = {
            "tool": "cathtrack",
            "source": "synthetic",
            "description": f"issue 13's other rig: {self!r}",
            "world_frame": "origin at the catheter base, x insertion direction, z up",
        }
        return Rig({"top": top, "side": side}, prov)
