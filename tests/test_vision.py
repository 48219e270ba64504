"""The vision chain, once (pipeline/vision.py): every caller goes through it, and its
frame-to-frame warm start tracks as well as the full chain."""

from __future__ import annotations

import ast
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pipeline.config import Config
from pipeline.recording import open_recording
from pipeline.simulate.scenarios import simulate
from pipeline.vision import VisionChain

ROOT = Path(__file__).resolve().parents[1]
# the stage functions a caller would compose if it did not go through the chain
STAGE_CALLS = {
    "segment",
    "carve",
    "filter_cloud",
    "fit_links",
    "refine_tip",
    "refine_centerline",
    "linkfit_from_centerline",
    "with_tip",
}
CALLERS = [
    "pipeline/run.py",
    "pipeline/batch.py",
    "pipeline/serve.py",
    "pipeline/replay.py",
    "pipeline/validate/vision.py",
    "pipeline/validate/prbm.py",
    "benchmarks/pipeline.py",
]


def _imported_names(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            names |= {a.asname or a.name for a in node.names}
    return names


@pytest.mark.parametrize("caller", CALLERS)
def test_callers_do_not_compose_the_stages_themselves(caller):
    names = _imported_names(ROOT / caller)
    assert not names & STAGE_CALLS, f"{caller} imports {sorted(names & STAGE_CALLS)}"


@pytest.mark.parametrize("caller", ["benchmarks/pipeline.py", "pipeline/validate/vision.py"])
def test_the_benchmark_and_the_validation_call_the_chain(caller):
    tree = ast.parse((ROOT / caller).read_text())
    assert "VisionChain" in _imported_names(ROOT / caller)
    calls = {
        n.func.attr
        for n in ast.walk(tree)
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute)
    }
    assert "from_recording" in calls and "trace" in calls


@pytest.fixture(scope="module")
def helix(tmp_path_factory):
    out = tmp_path_factory.mktemp("vision") / "helix"
    simulate("helix", out, frames=14, every=1, seed=7, workers=1, progress=False)
    return out


def _errors_mm(chain: VisionChain, frames) -> tuple[np.ndarray, int]:
    errs, warm = [], 0
    for fr in frames:
        v = chain.process(fr)
        assert v.status == "ok", v.reason
        warm += int(v.metrics.get("warm_start", 0))
        errs.append(np.linalg.norm(v.fit.tip_world - v.truth_tip_world) * 1e3)
    return np.array(errs), warm


def test_warm_start_tracks_consecutive_frames_as_well_as_the_full_chain(helix):
    rec = open_recording(helix)
    frames = list(rec)
    full, n_full = _errors_mm(VisionChain.from_recording(rec, Config()), frames)
    cfg = Config()
    cfg.tracking.warm_start = True
    cfg.tracking.full_every = 8
    warm, n_warm = _errors_mm(VisionChain.from_recording(rec, cfg), frames)
    assert n_full == 0
    # only the first frame runs the full chain; the others start from the last shape (each
    # searching an eighth of the images outside the boxes, which finds nothing here)
    assert n_warm == len(frames) - 1
    assert np.sqrt(np.mean(warm**2)) <= np.sqrt(np.mean(full**2)) + 0.002  # mm
    assert warm.max() < 0.05


def test_camera_threads_track_exactly_as_one_thread(helix):
    # [tracking] camera_threads = 2 (the default) segments the second camera on a thread of
    # its own: the same tips, covariances and verdicts as one thread, frame by frame
    rec = open_recording(helix)
    frames = list(rec)
    outs = {}
    for n in (1, 2):
        cfg = Config()
        cfg.tracking.warm_start = True
        cfg.tracking.camera_threads = n
        chain = VisionChain.from_recording(rec, cfg)
        outs[n] = [chain.process(fr) for fr in frames]
        assert (chain._camera_executor() is None) == (n == 1)
        assert (chain.camera_cpu_s > 0) == (n == 2)  # the threads' CPU, which a session counts
    for a, b in zip(outs[1], outs[2], strict=True):
        assert a.status == b.status == "ok" and a.quality == b.quality
        assert np.array_equal(a.fit.tip_world, b.fit.tip_world)
        assert np.array_equal(a.fit.joints_world, b.fit.joints_world)
        assert np.array_equal(a.tip_cov_world_m2, b.tip_cov_world_m2)
    assert sum(int(v.metrics.get("warm_start", 0)) for v in outs[2]) == len(frames) - 1
    # a run without warm_start puts its cores on frames: no camera threads
    assert VisionChain.from_recording(rec, Config())._camera_executor() is None


def test_warm_start_falls_back_when_the_catheter_leaves_the_boxes(helix):
    """The catheter reaching a box's edge (it moved out of the last silhouettes' boxes) runs
    the full chain, whose tip equals the untracked chain's."""
    rec = open_recording(helix)
    cfg = Config()
    cfg.tracking.warm_start = True
    chain = VisionChain.from_recording(rec, cfg)
    chain.process(rec.frame(0))
    # the boxes of a catheter that was half as long: the next frame's reaches their edges
    half = {c: (x0, y0, (x0 + x1) // 2, y1) for c, (x0, y0, x1, y1) in chain._track.boxes.items()}
    chain._track = replace(chain._track, boxes=half)
    v = chain.process(rec.frame(1))
    ref = VisionChain.from_recording(rec, Config()).process(rec.frame(1))
    assert "warm_start" not in v.metrics
    np.testing.assert_array_equal(v.fit.tip_world, ref.fit.tip_world)


def test_a_silhouette_outside_the_boxes_is_found_by_its_stripe(helix):
    """Something the ROI cannot see (not connected to the tracked catheter) is searched for one
    stripe of the image a frame ([tracking] full_every = 4: rows k mod 4 of 4): the frame whose
    stripe holds it runs the full chain, the frames before it are tracked."""
    rec = open_recording(helix)
    cfg = Config()
    cfg.tracking.warm_start = True
    cfg.tracking.full_every = 4
    chain = VisionChain.from_recording(rec, cfg)
    chain.process(rec.frame(0))
    cam = chain.cameras[0]
    H, W = rec.frame(0).images[cam].shape[:2]
    x0, y0, x1, y1 = chain._track.boxes[cam]
    # a dark 32 px square in stripe 2 (the third tracked frame's), away from the box
    k = 2
    ys = k * H // 4 + H // 8 - 16
    xs = 40 if x0 > 120 else x1 + 40
    assert xs + 32 < W and not (y0 - 32 <= ys < y1)

    def with_blob(fr):
        img = fr.images[cam].copy()
        img[ys : ys + 32, xs : xs + 32] = img[ys : ys + 32, xs : xs + 32] // 3
        return replace(fr, images={**fr.images, cam: img})

    frames = [with_blob(rec.frame(i)) for i in (1, 2, 3)]
    outs = [chain.process(fr) for fr in frames]
    assert [bool(v.metrics.get("warm_start", 0)) for v in outs] == [True, True, False]
    # the full chain ran on it: as the untracked chain
    v, ref = outs[2], VisionChain.from_recording(rec, Config()).process(frames[2])
    assert v.status == ref.status
    if v.status == "ok":
        np.testing.assert_array_equal(v.fit.tip_world, ref.fit.tip_world)
    # without the square, the same frames are all tracked
    chain3 = VisionChain.from_recording(rec, cfg)
    chain3.process(rec.frame(0))
    assert all(chain3.process(rec.frame(i)).metrics.get("warm_start") for i in (1, 2, 3))


def test_tip_covariance_grows_by_a_cap_pulled_along_its_axis():
    """A rendered arc whose cap's image is pulled out along the magnet's axis by a known 0.1 mm
    (the magnet rendered longer, as a shadow lengthens it): the refined tip moves out by about
    as much, which no outline residual shows (its covariance alone: NEES > 1000), but the
    body, joined to the magnet and measured from the known base, is as much too long;
    ``_tip_cov`` adds that along the axis (the closed form of
    pipeline/uncertainty.py length_covariance) and the truth is inside the 95 % ellipsoid.
    With the cap where it is nothing is added. Measured: tip 103.5 um out along the axis,
    the length from the known base 103.4 um long (113.3 um without the fitted base's offset
    along the insertion axis, -9.9 um), NEES 2090 -> 5.5; unperturbed: 3.3 um, NEES 2.7."""
    from calibration import Rig
    from pipeline.simulate.catheter import bigmag_catheter
    from pipeline.simulate.render import Renderer
    from pipeline.uncertainty import CHI2_3_95, length_covariance
    from pipeline.vision import _length_residual, _tip_cov

    rig = Rig.load(ROOT / "calibration" / "rigs" / "bigmag_synthetic.yaml")
    cat = bigmag_catheter()
    s = np.linspace(0.0, cat.length_m, 401)
    kappa, normal = 20.0, np.array([0.0, np.cos(0.3), np.sin(0.3)])
    pts = (np.sin(kappa * s) / kappa)[:, None] * np.array([1.0, 0, 0]) + (
        (1 - np.cos(kappa * s)) / kappa
    )[:, None] * normal
    T_world_base = np.eye(4)  # the base at the origin, inserting along +x (the arc's start)
    T_world_base[:3, :3] = np.column_stack([[0.0, 0, -1], [0.0, 1, 0], [1.0, 0, 0]])
    chain = VisionChain.from_config(Config(), rig, cat, T_world_base)
    # a start a fraction of a mm off the truth, as the carved fit gives
    wobble = 1e-4 * np.sin(np.arange(len(pts[::8])))[:, None] * normal
    start = chain.fit_centerline(pts[::8] + wobble)
    u_true = (pts[-1] - pts[-2]) / np.linalg.norm(pts[-1] - pts[-2])
    for delta in (0.0, 1e-4):
        longer = replace(cat, magnet_length_m=cat.magnet_length_m + delta)
        shape = np.vstack([pts, pts[-1] + delta * u_true]) if delta else pts
        s_m = np.append(s, s[-1] + delta) if delta else s
        masks = Renderer(rig, longer).masks(shape, s_m=s_m)
        ref = chain.refine(start, masks)
        assert not ref.reasons and ref.centerline is not None
        judged = chain.assess(ref.fit, None)
        before = _tip_cov(ref.tip, ref.fit)
        after = _tip_cov(ref.tip, ref.fit, judged, chain._length_ref())
        u = ref.tip.direction_world
        e = ref.tip.tip_world - pts[-1]
        C = ref.fit.centerline_world
        base_along = (C[0] - T_world_base[:3, 3]) @ T_world_base[:3, 2]
        # (the body's length with its samples' jitter taken out, pipeline/vision.py)
        residual = _length_residual(ref.fit, judged, chain._length_ref())[0]
        print(delta, "e_a", e @ u, "residual", residual, "base", base_along)
        # the length from the known base measures the along-axis error, and the fitted base's
        # offset (several um here) is not the tip's
        assert abs(residual - e @ u) < 5e-6 < abs(base_along)
        assert np.allclose(after - before, length_covariance(residual, u, before), atol=1e-18)
        nees_before = e @ np.linalg.solve(before, e)
        nees_after = e @ np.linalg.solve(after, e)
        if delta:
            assert 0.8 * delta < e @ u < 1.2 * delta
            assert nees_before > 1000 and nees_after < CHI2_3_95
        else:
            assert np.allclose(after, before) and nees_after < CHI2_3_95


def test_a_rigs_calibration_uncertainty_is_reported_not_held_against_the_frame():
    """The rig's stated calibration sigmas enter the tip covariance (the same in every frame)
    but not the frame's quality: a clean frame stays ok with a rig whose calibration alone
    lets the tip be ~1 mm off, and says how far (``check_tip_reach_rig_mm``)."""
    from calibration import Rig

    rec = open_recording(ROOT / "recordings" / "sample")
    frame = rec.frame(3)
    plain = VisionChain.from_recording(rec, Config()).process(frame)
    cams = {
        n: replace(c, sigma_f_px=5.0, sigma_c_px=5.0, sigma_rot_rad=1e-3, sigma_t_m=2e-4)
        for n, c in rec.rig.cameras.items()
    }
    from pipeline.segmentation.background import BackgroundModel

    cfg = Config()
    bg = BackgroundModel.from_recording(rec, cfg.segmentation)
    rig = Rig(cams, rec.rig.provenance)
    chain = VisionChain.from_config(
        cfg, rig, rec.catheter, rec.T_world_base, bg, cameras=rec.cameras
    )
    v = chain.process(frame)
    assert plain.quality == v.quality == "ok", v.quality_reason
    np.testing.assert_array_equal(v.fit.tip_world, plain.fit.tip_world)  # covariance only
    assert v.metrics["check_tip_reach_rig_mm"] > 0.5
    assert v.metrics["check_tip_reach_mm"] < 0.5
    # the covariance carries both: the total's reach is at least the rig's
    from pipeline.quality import tip_reach_m

    assert 1e3 * tip_reach_m(v.tip_cov_world_m2) >= v.metrics["check_tip_reach_rig_mm"]
    assert "check_tip_reach_rig_mm" not in plain.metrics


def test_tracked_frames_masks_in_lent_buffers_equal_new_ones(helix):
    """A tracked frame's masks written into the chain's two reused buffers a camera (cleared
    only where they were last written) are the masks new arrays get, frame after frame."""
    rec = open_recording(helix)
    cfg = Config()
    cfg.tracking.warm_start = True
    cfg.tracking.full_every = 10**6
    lent, fresh = VisionChain.from_recording(rec, cfg), VisionChain.from_recording(rec, cfg)
    seen_buffers: set[int] = set()
    warm = 0
    for fr in rec:
        a, ta = lent.trace(fr, _lend=True)
        b, tb = fresh.trace(fr)
        assert a.quality == b.quality
        np.testing.assert_array_equal(a.fit.tip_world, b.fit.tip_world)
        if a.metrics.get("warm_start"):
            warm += 1
            for cam in lent.cameras:
                seen_buffers.add(id(ta.silhouettes.masks[cam]))
                np.testing.assert_array_equal(ta.silhouettes.masks[cam], tb.silhouettes.masks[cam])
    assert warm >= len(rec) - 2
    assert len(seen_buffers) == 2 * len(lent.cameras)  # two buffers a camera, in turn


@pytest.fixture(scope="module")
def other_rig(tmp_path_factory):
    """`validate imaging`'s other-rig condition (1280x1024, fx 3000 px, oblique views), the
    40-frame sweep rendered as the protocol renders it."""
    from pipeline.simulate.imaging_render import imaging_sequence
    from pipeline.validate.imaging import render_condition

    return open_recording(render_condition(tmp_path_factory.mktemp("or"), "other-rig",
                                           imaging_sequence(40), 0))  # fmt: skip


def test_a_pose_passed_by_a_view_shift_gets_a_second_start(other_rig):
    """Frame 7 of the other rig: the magnet refined from the carved fit (0.9 mm off) lands on
    a wrong outline whose misfit the view-shift refit takes up (1.3 px against 0.25 px of
    outline noise); before the second start the frame was `ok` 0.37 mm off."""
    from pipeline.tip import outline_misfit_ratio, refine_tip

    chain = VisionChain.from_recording(other_rig, Config())
    fr = other_rig.frame(7)
    _, tr = chain.trace(fr)
    truth = fr.truth.centerline_world[-1]
    first = refine_tip(tr.fit, tr.silhouettes.masks, other_rig.rig.cameras, other_rig.catheter)
    assert outline_misfit_ratio(first) > 1.5
    assert np.linalg.norm(first.tip_world - truth) > 0.2e-3
    # the chain keeps the second start's pose, which fits its outline within the noise
    assert outline_misfit_ratio(tr.refinement.tip) <= 1.0
    assert np.linalg.norm(tr.refinement.fit.joints_world[-1] - truth) < 0.02e-3
    # and a frame whose first pose fits is left as it was: one refinement, no second start
    _, tr0 = chain.trace(other_rig.frame(6))
    again = refine_tip(tr0.fit, tr0.silhouettes.masks, other_rig.rig.cameras, other_rig.catheter)
    assert outline_misfit_ratio(again) <= 1.0
    np.testing.assert_array_equal(again.tip_world, tr0.refinement.tip.tip_world)
