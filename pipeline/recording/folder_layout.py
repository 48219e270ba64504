"""The recording folder's layout (``cathtrack-recording/1``): names, paths and checks that its
reader and writer share. ``recordings/README.md`` documents every key.

```
<recording>/
  recording.yaml        format: cathtrack-recording/1, name, rig, catheter, T_world_base, ...
  frames.csv            frame,t_ns,B_x,B_y,B_z[,optional columns...]
  images/{frame:06d}_{camera}.png         8- or 16-bit, grey or BGR
  images/background_{camera}.png          optional: the scene without the catheter
  recording.mcap                          instead of images/ and truth/masks/ PNGs, when
                                          recording.yaml says images_mcap: recording.mcap
  truth.npz                               optional (synthetic): centerline, tip, acting field
  truth/masks/{frame:06d}_{camera}.png    optional: exact silhouettes, 1-bit PNG
```
"""

from __future__ import annotations

import re

import numpy as np

FORMAT_NAME = "cathtrack-recording"
FORMAT_VERSION = 1
FORMAT_STRING = f"{FORMAT_NAME}/{FORMAT_VERSION}"
BASE_COLUMNS = ("frame", "t_ns", "B_x", "B_y", "B_z")
GRADIENT_FORCE_COLUMNS = ("F_x", "F_y", "F_z")  # optional: gradient force on the magnet (N)
IMAGE_PATTERN = "images/{frame:06d}_{camera}.png"
BACKGROUND_PATTERN = "images/background_{camera}.png"
MASK_PATTERN = "truth/masks/{frame:06d}_{camera}.png"
TRUTH_FILE = "truth.npz"
# recording.yaml key naming the MCAP file that holds the images and masks instead of PNG files
# (pipeline/recording/mcap_images.py); the writer's ``image_format="mcap"``
IMAGES_MCAP_KEY = "images_mcap"
IMAGES_MCAP_FILE = "recording.mcap"
IMAGE_FORMATS = ("png", "mcap")

# base +z (insertion axis) = world +x, base y = world y, base x = world -z (DESIGN.md)
DEFAULT_T_WORLD_BASE = np.array(
    [[0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def check_pose(value, source: str) -> np.ndarray:
    """``T_world_base`` as a finite 4x4 rigid transform (a proper rotation), else ``ValueError``."""
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{source}: T_world_base must be a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{source}: T_world_base rotation is not orthonormal")
    return T


def check_format(value, source: str) -> None:
    """``ValueError`` unless ``value`` is this reader's ``cathtrack-recording/<version>``."""
    m = re.fullmatch(rf"{FORMAT_NAME}/(\d+)", str(value)) if value is not None else None
    if m is None:
        raise ValueError(f"{source}: not a cathtrack recording (format: {value!r})")
    if int(m.group(1)) != FORMAT_VERSION:
        raise ValueError(
            f"{source}: unknown format version {value!r}; this cathtrack reads {FORMAT_STRING!r}"
        )
