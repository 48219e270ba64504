"""What the segmentation knows before it looks: the catheter's base in each image and the
width of its tube there (issue 13, item 2: "a tube of known image width along a connected
path from the known base").

The base pose ``T_world_base`` (its origin is where the body leaves the inserter, its z axis
the insertion direction, as pipeline/simulate and pipeline/fitting use it) is projected into
each camera. The tube's image width is the pinhole scale at the base's depth, ``2 r f / z``
(a 2 mm body 300 mm from a 4000 px lens is ~27 px); the body moves in depth by a few cm over a
workspace, so this is a scale, not an exact width. ``length_px`` is the catheter's length at
the same scale: the longest image the catheter can have (a shape parallel to the image
plane); ``area_px`` the area of that image, the reference of the "fraction of the expected
tube length found" quality figure (a silhouette's area over it: foreshortening lowers it, a
shadow or clutter kept raises it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TubePrior:
    """One camera's prior, in that camera's pixels (x right, y down, as OpenCV)."""

    base_px: tuple[float, float]  # the catheter's base (T_world_base's origin) projected
    axis_px: tuple[float, float]  # unit image direction of the insertion axis at the base
    tube_width_px: float  # the body's diameter in pixels at the base's depth
    length_px: float  # the catheter's length at the same scale
    area_px: float  # its silhouette's area parallel to the image plane (body and magnet)
    image_size: tuple[int, int]  # (width, height) of the camera's images

    def base_in_view(self, margin_px: float = 0.0) -> bool:
        """Whether the base projects inside the image (grown by ``margin_px``)."""
        x, y = self.base_px
        W, H = self.image_size
        m = margin_px
        return bool(np.isfinite(x) and np.isfinite(y) and -m <= x < W + m and -m <= y < H + m)

    @property
    def base_radius_px(self) -> float:
        """How far from ``base_px`` a silhouette counts as starting at the base: a tube width
        (calibration error moves the base by a pixel or two, a sheath can hide a few mm)."""
        return max(2.0 * self.tube_width_px, 12.0)


def tube_prior(rig, catheter, T_world_base: np.ndarray) -> dict[str, TubePrior]:
    """The prior of every camera of ``rig`` (calibration.Rig) for a catheter (pipeline.types.
    Catheter: its body radius and length) whose base pose is ``T_world_base`` (4 x 4, m).

    Raises ValueError when the base is behind a camera (no depth to scale the tube by).
    """
    T = np.asarray(T_world_base, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"tube_prior: T_world_base must be a finite 4 x 4 pose, got {T.shape}")
    base_world, axis_world = T[:3, 3], T[:3, 2]
    step_m = 0.005  # along the insertion axis: far enough for a direction, inside the view
    # half the silhouette of a straight catheter (radius x length of body and magnet)
    body_m = float(catheter.length_m) - float(catheter.magnet_length_m)
    area_m2 = float(catheter.body_radius_m) * body_m
    if catheter.magnet_length_m > 0 and catheter.magnet_radius_m > 0:
        area_m2 += float(catheter.magnet_radius_m) * float(catheter.magnet_length_m)
    else:
        area_m2 += float(catheter.body_radius_m) * float(catheter.magnet_length_m)
    out = {}
    for name, cam in rig.cameras.items():
        z = float(cam.to_camera(base_world[None])[0, 2])
        if not z > 0:
            raise ValueError(f"tube_prior: the catheter's base is behind camera {name!r}")
        uv = cam.project(np.stack([base_world, base_world + step_m * axis_world]))
        d = uv[1] - uv[0]
        n = float(np.hypot(*d))
        axis = (float(d[0] / n), float(d[1] / n)) if n > 1e-9 else (0.0, 0.0)
        f_px = 0.5 * float(cam.K[0, 0] + cam.K[1, 1])
        out[name] = TubePrior(
            base_px=(float(uv[0, 0]), float(uv[0, 1])),
            axis_px=axis,
            tube_width_px=2.0 * float(catheter.body_radius_m) * f_px / z,
            length_px=float(catheter.length_m) * f_px / z,
            area_px=2.0 * area_m2 * (f_px / z) ** 2,
            image_size=(int(cam.image_size[0]), int(cam.image_size[1])),
        )
    return out
