"""Compliance identification (thesis eq. 2.35, 2.36) on synthetic PRBM sequences with known
stiffness: exact without noise, bootstrap intervals covering the truth with noise, the delay."""

from dataclasses import replace

import numpy as np
import pytest

from pipeline.compliance import ComplianceModel, estimate_delay, identify
from pipeline.prbm import Prbm, Stiffness
from pipeline.simulate.catheter import bigmag_catheter

T_WB = np.eye(4)
T_WB[:3, :3] = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
G = np.array([0.0, 0.0, -9.81])
N = 3


def _catheter():
    """The BigMag catheter of the simulator, with a uniform EI."""
    return replace(bigmag_catheter(), EI_Nm2=1e-4)


def _helix_fields(F, seed=0):
    # A field turning about the insertion axis (world x) with a slowly varying cone angle, like
    # the thesis' helical trajectory, plus a little jitter so that all angles are excited.
    t = np.arange(F) * 0.1
    phi = 2 * np.pi * t / 8.0
    cone = 0.6 + 0.4 * np.sin(2 * np.pi * t / 37.0)
    b = 0.03
    B = b * np.stack([np.cos(cone), np.sin(cone) * np.cos(phi), np.sin(cone) * np.sin(phi)], axis=1)
    return B + 5e-4 * np.random.default_rng(seed).standard_normal(B.shape)


TRUE = Stiffness(
    np.array([[0.0052, 0.0047], [0.0031, 0.0035], [0.0026, 0.0024]]),
    np.array([[-0.0009, -0.0006], [-0.0004, -0.0007], [-0.0003, -0.0002]]),
)


def _synthetic(F, stiffness, seed=0):
    fields = _helix_fields(F, seed)
    truth = Prbm.from_catheter(_catheter(), N, "start", compliance=stiffness)
    theta, _, ok = truth.solve_sequence(fields, G, T_WB)
    assert ok.all()
    return theta[:F], fields[:F]


def test_linear_identification_is_exact_without_noise():
    lin = Stiffness(TRUE.linear_Nm_per_rad, np.zeros((N, 2)))
    theta, fields = _synthetic(300, lin)
    prior = Prbm.from_catheter(_catheter(), N, "start")  # physics prior, deliberately different
    assert not np.allclose(prior.stiffness.linear_Nm_per_rad, lin.linear_Nm_per_rad, rtol=0.1)
    est = identify(prior, theta, fields, G, T_WB, delay=0, bootstrap=0)
    np.testing.assert_allclose(est.linear_Nm_per_rad, lin.linear_Nm_per_rad, rtol=1e-9)
    assert est.residual_rms_Nm < 1e-12
    assert 1.0 <= est.cond < 20
    np.testing.assert_allclose(est.compliance_rad_per_Nm, 1 / lin.linear_Nm_per_rad)


def test_cubic_identification_is_exact_without_noise():
    theta, fields = _synthetic(300, TRUE)
    prior = Prbm.from_catheter(_catheter(), N, "start")
    est = identify(prior, theta, fields, G, T_WB, cubic=True, delay=0, bootstrap=0)
    np.testing.assert_allclose(est.linear_Nm_per_rad, TRUE.linear_Nm_per_rad, rtol=1e-8)
    np.testing.assert_allclose(est.cubic_Nm_per_rad3, TRUE.cubic_Nm_per_rad3, rtol=1e-6, atol=1e-12)
    # The identified model reproduces the angles.
    back = Prbm.from_catheter(_catheter(), N, "start", compliance=est)
    th2, _, _ = back.solve_sequence(fields, G, T_WB)
    np.testing.assert_allclose(th2, theta, atol=1e-9)


def test_injected_delay_is_recovered_and_compensated():
    lin = Stiffness(TRUE.linear_Nm_per_rad, np.zeros((N, 2)))
    theta, fields = _synthetic(400, lin)
    d = 19  # the thesis' finddelay estimate, in frames
    # The recording logs the commanded field at f and angles that answer the field of f - d.
    rec_theta = np.concatenate([np.full((d, N, 2), np.nan), theta[:-d]])
    rec_fields = fields
    prior = Prbm.from_catheter(_catheter(), N, "start")
    est = identify(prior, rec_theta, rec_fields, G, T_WB, delay="auto", max_delay=40, bootstrap=0)
    assert est.delay_frames == d
    np.testing.assert_allclose(est.linear_Nm_per_rad, lin.linear_Nm_per_rad, rtol=1e-9)
    # Without compensation the fit is visibly wrong.
    wrong = identify(prior, rec_theta, rec_fields, G, T_WB, delay=0, bootstrap=0)
    assert np.abs(wrong.linear_Nm_per_rad / lin.linear_Nm_per_rad - 1).max() > 0.05


def test_estimate_delay_on_shifted_signals():
    rng = np.random.default_rng(1)
    x = np.cumsum(rng.standard_normal((500, 4)), axis=0)
    for d in (0, 3, 25):
        y = np.roll(x, d, axis=0)
        y[:d] = np.nan
        assert estimate_delay(x, 2.5 * y + 1.0, 40) == d


def test_bootstrap_interval_covers_truth_with_noise(tmp_path):
    lin = Stiffness(TRUE.linear_Nm_per_rad, np.zeros((N, 2)))
    theta, fields = _synthetic(600, lin)
    rng = np.random.default_rng(7)
    noisy = theta + 0.004 * rng.standard_normal(theta.shape)  # ~0.2° of vision noise
    prior = Prbm.from_catheter(_catheter(), N, "start")
    est = identify(prior, noisy, fields, G, T_WB, delay=0, bootstrap=300, block_frames=1, seed=3)
    lo, hi = est.ci95_linear_Nm_per_rad[..., 0], est.ci95_linear_Nm_per_rad[..., 1]
    covered = (lo <= lin.linear_Nm_per_rad) & (lin.linear_Nm_per_rad <= hi)
    assert covered.sum() >= 2 * N - 1  # 95 % intervals: at most one miss of six
    assert np.all(hi - lo > 0)
    np.testing.assert_allclose(est.linear_Nm_per_rad, lin.linear_Nm_per_rad, rtol=0.05)
    # Round trip through the YAML file.
    path = tmp_path / "C.yaml"
    est.save(path)
    back = ComplianceModel.load(path)
    np.testing.assert_allclose(back.linear_Nm_per_rad, est.linear_Nm_per_rad, rtol=1e-10)
    np.testing.assert_allclose(back.ci95_linear_Nm_per_rad, est.ci95_linear_Nm_per_rad, rtol=1e-10)
    assert back.delay_frames == est.delay_frames and back.model == "linear"
    assert not list(tmp_path.glob(".C.yaml.*"))  # no temporary file left


def test_bad_input_raises(tmp_path):
    prior = Prbm.from_catheter(_catheter(), N, "start")
    with pytest.raises(ValueError, match="joints"):
        identify(prior, np.zeros((10, 4, 2)), np.zeros((10, 3)), G, T_WB, delay=0)
    with pytest.raises(ValueError, match="fields_world_T"):
        identify(prior, np.zeros((10, N, 2)), np.zeros((9, 3)), G, T_WB, delay=0)
    across = np.tile([0.0, 0.03, 0.0], (10, 1))  # a torque, but angles that never move
    with pytest.raises(ValueError, match=r"degenerate excitation: joint 0 axis x.*do not vary"):
        identify(prior, np.zeros((10, N, 2)), across, G, T_WB, delay=0, bootstrap=0)
    with pytest.raises(ValueError, match="no magnetic torque: the field is zero"):
        identify(prior, np.zeros((10, N, 2)), np.zeros((10, 3)), G, T_WB, delay=0, bootstrap=0)
    bad = tmp_path / "x.yaml"
    bad.write_text("format: other\n")
    with pytest.raises(ValueError, match="not a cathtrack-compliance"):
        ComplianceModel.load(bad)


def test_cubic_fit_keeps_the_spring_monotone_over_the_observed_range():
    from pipeline.compliance import fit_stiffness

    x = np.linspace(-0.5, 0.5, 101)
    theta = np.stack([x, 0.7 * x], axis=1)[:, None, :]  # (F, 1, 2)
    tau = 0.01 * theta - 0.05 * theta**3  # folds at |theta| = 0.26 rad: inside the data
    K1f, K3f, *_ = fit_stiffness(theta, tau, cubic=True, monotone_margin=0)
    np.testing.assert_allclose(K1f, 0.01, rtol=1e-9)  # the thesis' free fit recovers the law
    np.testing.assert_allclose(K3f, -0.05, rtol=1e-9)
    K1, K3, *_, bounded = fit_stiffness(theta, tau, cubic=True, return_bounded=True)
    assert bounded.all()
    for a in range(2):
        a_max = 1.5 * np.abs(theta[:, 0, a]).max()
        q = np.linspace(0, a_max, 200)
        assert np.all(np.diff(K1[0, a] * q + K3[0, a] * q**3) > -1e-15)


def test_output_error_identification_resists_vision_outliers():
    lin = Stiffness(TRUE.linear_Nm_per_rad, np.zeros((N, 2)))
    theta, fields = _synthetic(150, lin)
    rng = np.random.default_rng(11)
    noisy = theta + 0.01 * rng.standard_normal(theta.shape)
    bad = rng.choice(150, 12, replace=False)  # 8 % of the frames: fitter failures
    noisy[bad] += rng.choice([-1, 1], size=(12, N, 2)) * 0.4
    prior = Prbm.from_catheter(_catheter(), N, "start")
    eq = identify(prior, noisy, fields, G, T_WB, delay=0, bootstrap=0)
    out = identify(prior, noisy, fields, G, T_WB, delay=0, method="output")
    err_eq = np.abs(eq.linear_Nm_per_rad / lin.linear_Nm_per_rad - 1).max()
    err_out = np.abs(out.linear_Nm_per_rad / lin.linear_Nm_per_rad - 1).max()
    assert err_out < 0.05 and err_out < err_eq / 3
    lo, hi = out.ci95_linear_Nm_per_rad[..., 0], out.ci95_linear_Nm_per_rad[..., 1]
    assert np.all(lo < out.linear_Nm_per_rad) and np.all(out.linear_Nm_per_rad < hi)
    assert out.meta["method"] == "output"
    assert out.meta["output_error_rms_rad"] <= out.meta["output_error_rms_rad_before"]


def test_output_error_identification_steps_over_stiffnesses_without_equilibrium(monkeypatch):
    """A trial step to a stiffness whose solve diverges in some frames (NaN angles there) is a
    rejected step, not the end of the identification: the fit stays on the side with
    equilibria, near the truth. (A divergence inside a finite-difference column is the other
    case: the next test.)"""
    lin = Stiffness(TRUE.linear_Nm_per_rad, np.zeros((N, 2)))
    theta, fields = _synthetic(150, lin)
    noisy = theta + 0.01 * np.random.default_rng(3).standard_normal(theta.shape)
    real = Prbm.solve_sequence
    hits = []

    def diverging(self, *a, **kw):  # the real solve, with two frames lost below a stiffness
        th, tips, ok = real(self, *a, **kw)
        # the fit runs from the equation-error start (0.992x the true K1[0, 0] with this noise)
        # to 1.006x: the solves past 1.003x diverge
        if self.stiffness.linear_Nm_per_rad[0, 0] > 1.003 * lin.linear_Nm_per_rad[0, 0]:
            hits.append(1)
            th, ok = th.copy(), ok.copy()
            th[[5, 77]] = np.nan
            ok[[5, 77]] = False
        return th, tips, ok

    monkeypatch.setattr(Prbm, "solve_sequence", diverging)
    prior = Prbm.from_catheter(_catheter(), N, "start")
    out = identify(prior, noisy, fields, G, T_WB, delay=0, method="output")
    assert hits  # the fit did try stiffnesses without equilibrium
    assert np.all(np.isfinite(out.linear_Nm_per_rad))
    assert np.abs(out.linear_Nm_per_rad / lin.linear_Nm_per_rad - 1).max() < 0.05


def test_solves_diverging_in_a_jacobian_column_give_a_reason_not_scipys_words(monkeypatch):
    """Solves that diverge only a finite-difference step away from the fit's point (NaN in a
    Jacobian column: what validate imaging's coil-edge run met) end the identification with
    its reason; scipy's SVD used to raise "array must not contain infs or NaNs"."""
    lin = Stiffness(TRUE.linear_Nm_per_rad, np.zeros((N, 2)))
    theta, fields = _synthetic(150, lin)
    noisy = theta + 0.01 * np.random.default_rng(3).standard_normal(theta.shape)
    real = Prbm.solve_sequence
    seen = []

    def diverging(self, *a, **kw):  # the real solve; NaN a tiny step of K1[1, 1] off a point
        th, tips, ok = real(self, *a, **kw)
        k = self.stiffness.linear_Nm_per_rad[1, 1]
        if any(0 < abs(np.log(k / s)) < 1e-5 for s in seen):
            th = th.copy()
            th[[5, 77]] = np.nan
        seen.append(k)
        return th, tips, ok

    monkeypatch.setattr(Prbm, "solve_sequence", diverging)
    prior = Prbm.from_catheter(_catheter(), N, "start")
    with pytest.raises(ValueError, match="no equilibrium in some frames") as e:
        identify(prior, noisy, fields, G, T_WB, delay=0, method="output")
    assert "infs or NaNs" not in str(e.value)


# ------------------------------------------------- identification says why it cannot


def _tangent_fields(F, model, gravity):
    """A field of varying magnitude along the tip of the catheter's shape under its weight
    alone (straight without gravity): m x B = 0 there in every frame, so that shape is the
    equilibrium whatever the stiffness and the field's magnitude."""
    sag = model.solve(np.zeros(3), gravity, T_WB)
    mag = 0.03 * (0.5 + 0.5 * np.sin(np.arange(F) / 7.0))
    return mag[:, None] * sag.T_world_tip[:3, 2][None, :]


def _identify_strictly(*args, **kw):
    """identify() with every warning an error (no overflow, no scipy message on the way)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return identify(*args, **kw)


@pytest.mark.parametrize("method", ["pinv", "output"])
@pytest.mark.parametrize("cubic", [False, True])
@pytest.mark.parametrize("gravity", [np.zeros(3), G], ids=["no-gravity", "gravity"])
def test_no_magnetic_torque_is_the_reason_given(method, cubic, gravity):
    """Field along the tip tangent: the angles (vision noise on the straight or sagging
    catheter) do not depend on the stiffness. Was: a negative stiffness (pinv), the prior
    returned as if identified (output), or raw scipy messages and an overflow warning."""
    prior = Prbm.from_catheter(_catheter(), N, "start")
    fields = _tangent_fields(200, prior, gravity)
    theta, _, _ = prior.solve_sequence(fields, gravity, T_WB)
    noisy = theta + 1e-3 * np.random.default_rng(2).standard_normal(theta.shape)
    with pytest.raises(ValueError, match=r"no magnetic torque.*along the tip"):
        _identify_strictly(
            prior, noisy, fields, gravity, T_WB, cubic=cubic, method=method, bootstrap=20
        )


@pytest.mark.parametrize("method", ["pinv", "output"])
@pytest.mark.parametrize("delay", ["auto", 0])
def test_too_few_frames_is_the_reason_given(method, delay):
    lin = Stiffness(TRUE.linear_Nm_per_rad, np.zeros((N, 2)))
    theta, fields = _synthetic(3, lin)
    prior = Prbm.from_catheter(_catheter(), N, "start")
    with pytest.raises(ValueError, match=r"too few frames: 3 .* at least 10"):
        _identify_strictly(prior, theta, fields, G, T_WB, delay=delay, method=method)


@pytest.mark.parametrize("method", ["pinv", "output"])
@pytest.mark.parametrize("cubic", [False, True])
def test_the_same_field_in_every_frame_is_a_degenerate_excitation(method, cubic):
    """One field held for the whole recording: no delay can be found (nothing moves), and a
    cubic law needs angles that vary; the linear stiffness of a given delay is identified
    from the one equilibrium (K1 = tau / theta, exact without noise)."""
    lin = Stiffness(TRUE.linear_Nm_per_rad, np.zeros((N, 2)))
    fields = np.repeat(_helix_fields(1), 100, axis=0)
    truth = Prbm.from_catheter(_catheter(), N, "start", compliance=lin)
    theta, _, _ = truth.solve_sequence(fields, G, T_WB)
    noisy = theta + 1e-3 * np.random.default_rng(4).standard_normal(theta.shape)
    prior = Prbm.from_catheter(_catheter(), N, "start")
    with pytest.raises(ValueError, match=r"degenerate excitation: the field .* same"):
        _identify_strictly(prior, noisy, fields, G, T_WB, cubic=cubic, method=method)
    if cubic:
        with pytest.raises(ValueError, match=r"degenerate excitation: joint 0 axis x"):
            _identify_strictly(prior, noisy, fields, G, T_WB, cubic=True, delay=0, method=method)
    else:
        est = _identify_strictly(prior, theta, fields, G, T_WB, delay=0, method=method)
        np.testing.assert_allclose(est.linear_Nm_per_rad, lin.linear_Nm_per_rad, rtol=1e-6)


def test_frames_without_a_field_take_no_part():
    """A recording with gaps in its field log (issue 14: such frames keep their vision): the
    delay is still found and the stiffness is what the other frames give, exactly."""
    lin = Stiffness(TRUE.linear_Nm_per_rad, np.zeros((N, 2)))
    theta, fields = _synthetic(400, lin)
    d = 7
    rec_theta = np.concatenate([np.full((d, N, 2), np.nan), theta[:-d]])
    gaps = fields.copy()
    gaps[[30, 31, 32, 200, 333]] = np.nan
    prior = Prbm.from_catheter(_catheter(), N, "start")
    est = _identify_strictly(prior, rec_theta, gaps, G, T_WB, max_delay=40, bootstrap=0)
    assert est.delay_frames == d
    assert est.frames_used == 400 - d - 5  # the shift drops d pairs, the gaps five
    np.testing.assert_allclose(est.linear_Nm_per_rad, lin.linear_Nm_per_rad, rtol=1e-9)
