"""The thesis' noise protocol (appendix .2.5) on a carved cloud, as `cathtrack validate vision`
runs it (issue 13 item 7): uniform noise of 10, 50 and 90 % of the body radius on the x and y
of every point of the 60 deg arc's carved and filtered cloud, the cloud fitter alone, the mean
shift of the joints against the noise-free cloud's fit. Targets: half the thesis' 0.07 / 0.2 /
0.38 mm."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import Config
from pipeline.recording import open_recording
from pipeline.simulate.scenarios import simulate
from pipeline.types import Cloud
from pipeline.vision import VisionChain

TARGET_MM = {10: 0.035, 50: 0.10, 90: 0.19}


@pytest.fixture(scope="module")
def carved(tmp_path_factory):
    out = tmp_path_factory.mktemp("noise") / "arc"
    simulate("constant-curvature", out, frames=1, every=1, seed=0, workers=1, progress=False)
    rec = open_recording(out)
    cfg = Config()
    cfg.fitting.n_links = 7  # as protocol A1 (8 origins, Tab. 3.1)
    chain = VisionChain.from_recording(rec, cfg)
    _out, trace = chain.trace(next(iter(rec)))
    return chain, trace.filtered, rec.catheter


def test_joints_shift_less_than_half_the_thesis_on_a_carved_cloud(carved):
    chain, filt, cat = carved
    ref = chain.fit(filt)
    rng = np.random.default_rng(11)
    for frac, target in TARGET_MM.items():
        a = frac / 100 * cat.body_radius_m
        shifts = []
        for _ in range(8):
            P = filt.points_world.copy()
            P[:, :2] += rng.uniform(-a, a, (len(P), 2))  # thesis .2.5: uniform, on x and y
            fit = chain.fit(Cloud(P, filt.voxel_m))
            shifts.append(np.linalg.norm(fit.joints_world - ref.joints_world, axis=1).mean())
        assert 1e3 * np.mean(shifts) <= target, (frac, 1e3 * np.round(shifts, 6))
