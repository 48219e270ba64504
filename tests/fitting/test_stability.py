"""The cloud fitter moves its joints continuously with the cloud (issue 13, item 7).

Carved clouds of the simulator's catheter (its masks in the rig's two cameras, the C++ carver,
the filter), changed by what must not matter: a 1e-9 m jitter of every point (before the ends
were found from smooth point densities, a one-ulp change moved joints by up to 3 mm) and one
surface voxel added or removed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from calibration.rig import Rig
from pipeline.carving import Grid, carve, synthetic_catheter_scene
from pipeline.config import Config
from pipeline.filtering import filter_cloud
from pipeline.fitting import fit_links
from pipeline.simulate.catheter import bigmag_catheter
from pipeline.types import Cloud

RIG = Path(__file__).resolve().parents[2] / "calibration" / "rigs" / "bigmag_synthetic.yaml"
T_WB = np.array([[0.0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])
VOXEL = 5e-4
NEIGHBOURS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])


@pytest.fixture(scope="module")
def carved_clouds():
    """Filtered carved clouds of 3-D bends from 20 to 130 deg, as float32 (as the run's)."""
    rig = Rig.load(RIG)
    cams = [rig.cameras[n] for n in sorted(rig.cameras)]
    cfg = Config()
    grid = Grid(np.array(cfg.carving.lo_m), np.array(cfg.carving.hi_m), VOXEL)
    cat = bigmag_catheter()
    out = []
    for kappa, tau in ((8.0, 3.0), (25.0, 5.0), (45.0, -8.0)):
        scene = synthetic_catheter_scene(cams, kappa_per_m=kappa, tau_per_m=tau)
        carved = carve(scene.masks, cams, grid, rule=cfg.carving.rule)
        filt = filter_cloud(carved, cfg.filtering, T_WB, cat)
        P = filt.points_world.astype(np.float32).astype(np.float64)
        out.append((P, cat))
    return out


def _fit(P, cat):
    return fit_links(Cloud(P, VOXEL), Config().fitting, T_WB, cat).joints_world


def _surface_voxel_changed(P: np.ndarray, rng, add: bool) -> np.ndarray:
    """P with one voxel on its surface (fewer than six face neighbours) removed, or a voxel
    added beside one."""
    ijk = np.rint(P / VOXEL).astype(np.int64)
    keys = {tuple(k) for k in ijk}
    n_nb = np.array([sum(tuple(k + n) in keys for n in NEIGHBOURS) for k in ijk])
    i = int(rng.choice(np.flatnonzero(n_nb < 6)))
    if not add:
        return np.delete(P, i, axis=0)
    free = [n for n in NEIGHBOURS if tuple(ijk[i] + n) not in keys]
    return np.vstack([P, P[i] + free[int(rng.integers(len(free)))] * VOXEL])


def test_a_nanometre_jitter_moves_no_joint(carved_clouds):
    rng = np.random.default_rng(0)
    for P, cat in carved_clouds:
        J0 = _fit(P, cat)
        for _ in range(3):
            J = _fit(P + rng.uniform(-1e-9, 1e-9, P.shape), cat)
            shift = np.linalg.norm(J - J0, axis=1).max()
            assert shift < 0.01 * VOXEL, shift  # issue target: well under 0.1 voxel


def test_one_surface_voxel_moves_the_joints_by_a_fraction_of_a_voxel(carved_clouds):
    rng = np.random.default_rng(1)
    shifts = []
    for P, cat in carved_clouds:
        J0 = _fit(P, cat)
        for add in (False, True, False, True):
            J = _fit(_surface_voxel_changed(P, rng, add), cat)
            shifts.append(np.linalg.norm(J - J0, axis=1).max() / VOXEL)
    # issue target: < 0.1 voxel for every joint
    assert max(shifts) < 0.1, np.round(shifts, 3)
