"""Filtering against the ground truth of a two-view visual hull around a known tube."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from calibration.rig import Rig
from pipeline.carving import Grid, carve, synthetic_catheter_scene
from pipeline.config import FilteringConfig
from pipeline.filtering import _components, filter_cloud, phantom_fraction, tube_distance
from pipeline.simulate.catheter import bigmag_catheter
from pipeline.simulate.scenarios import planar_shape_world
from pipeline.types import Cloud

RIG = Path(__file__).resolve().parents[1] / "calibration" / "rigs" / "bigmag_synthetic.yaml"
T_WB = np.array([[0.0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], [0, 0, 0, 1]])
VOXEL = 4e-4


def radius_at(s, cat):
    return np.where(s >= cat.length_m - cat.magnet_length_m, cat.magnet_radius_m, cat.body_radius_m)


def two_view_hull(bend_deg, azimuth_deg, cat):
    """Voxel centres whose top (along z) and side (along y) projections fall in the tube's
    orthographic silhouettes: what carving from two orthogonal views keeps."""
    s = np.linspace(0.0, cat.length_m, 2000)
    k = math.radians(bend_deg) / cat.body_length_m
    C, _, _ = planar_shape_world(
        T_WB, s, np.array([0.0, cat.body_length_m]), np.array([k]), math.radians(azimuth_deg)
    )
    lo, hi = C.min(0) - 4e-3, C.max(0) + 4e-3
    ax = [np.arange(lo[i], hi[i], VOXEL) for i in range(3)]
    G = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    r = radius_at(s, cat)
    keep = np.ones(len(G), bool)
    for drop in (2, 1):  # top view drops z, side view drops y
        axes = [a for a in range(3) if a != drop]
        d, j = cKDTree(C[:, axes]).query(G[:, axes])
        keep &= d <= r[j]
    return s, C, G[keep]


def test_tube_distance_matches_the_analytic_line():
    C = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]])
    P = np.array([[0.005, 0.003, 0.004], [0.015, -0.001, 0.0], [0.025, 0.0, 0.0]])
    d, s = tube_distance(P, C)
    assert np.allclose(d, [0.005, 0.001, 0.005]) and np.allclose(s, [0.005, 0.015, 0.02])


def test_outliers_removed_body_kept_phantom_reduced():
    cat = bigmag_catheter()
    _s, C, H = two_view_hull(100.0, 40.0, cat)
    rng = np.random.default_rng(0)
    junk = rng.uniform([-0.01, -0.03, -0.03], [0.05, 0.03, 0.03], (150, 3))  # specks
    blob = np.array([0.03, -0.02, -0.02]) + rng.normal(0, 1e-3, (80, 3))  # a carved clutter blob
    far = np.array([[0.2, 0.0, 0.0], [0.0, 0.5, 0.0]])  # outside the workspace
    P = np.vstack([H, junk, blob, far])
    before = phantom_fraction(
        H, C, cat.body_radius_m, cat.magnet_radius_m, cat.magnet_length_m, VOXEL
    )
    assert before > 0.15  # the square prism around the disc, and more in the bend
    out = filter_cloud(Cloud(P, VOXEL), FilteringConfig(), T_world_base=T_WB, catheter=cat)
    injected = np.vstack([junk, blob, far])
    survivors = cKDTree(out.points_world).query(injected)[0] < 1e-12
    # specks that happen to fall inside the hull's own volume are indistinguishable from it
    d_j, _ = tube_distance(injected, C)
    assert not survivors[d_j > 4 * cat.magnet_radius_m].any()
    assert not survivors[len(junk) :].any()  # the blob and the far points
    after = phantom_fraction(
        out.points_world, C, cat.body_radius_m, cat.magnet_radius_m, cat.magnet_length_m, VOXEL
    )
    assert after < 0.7 * before, (before, after)

    # along the body, where the geometry allows it, the phantom is trimmed almost entirely
    def body_phantom(Q):
        d, sq = tube_distance(Q, C)
        b = sq < 0.035
        return float(np.mean(d[b] > cat.body_radius_m + VOXEL))

    assert body_phantom(H) > 0.2 and body_phantom(out.points_world) < 0.02
    # the body itself survives: hull voxels inside the true tube are kept
    d_h, s_h = tube_distance(H, C)
    inside = H[d_h <= radius_at(s_h, cat) - VOXEL]
    kept = cKDTree(out.points_world).query(inside)[0] < 1e-9
    assert kept.mean() >= 0.99


def test_options_and_errors():
    cat = bigmag_catheter()
    _, _C, H = two_view_hull(40.0, 0.0, cat)
    ds = filter_cloud(
        Cloud(H, VOXEL), FilteringConfig(downsample_m=1e-3, tube_trim=False), T_world_base=T_WB
    )
    assert 0 < len(ds) < len(H) and ds.voxel_m == 1e-3
    with pytest.raises(ValueError, match="workspace"):
        filter_cloud(Cloud(H + 1.0, VOXEL), FilteringConfig(), T_world_base=T_WB)
    with pytest.raises(ValueError, match="shape"):
        filter_cloud(Cloud(np.zeros((4, 2)), VOXEL), FilteringConfig())


def union_find_components(ijk):
    """Reference: 26-connected components of voxels by union-find over a dict of voxels."""
    where = {tuple(v): i for i, v in enumerate(ijk.tolist())}
    parent = list(range(len(ijk)))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    offsets = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)]
    for i, (x, y, z) in enumerate(ijk.tolist()):
        for a, b, c in offsets:
            j = where.get((x + a, y + b, z + c))
            if j is not None:
                parent[root(i)] = root(j)
    return np.array([root(i) for i in range(len(ijk))])


def same_partition(a, b):
    # two labelings are the same partition when each label of one maps to one label of the other
    pairs = set(zip(a.tolist(), b.tolist(), strict=True))
    return len(pairs) == len(set(a.tolist())) == len(set(b.tolist()))


def test_voxel_components_equal_union_find():
    rng = np.random.default_rng(3)
    ijk = np.unique(rng.integers(0, 14, (700, 3)), axis=0)  # sparse enough for many components
    ref = union_find_components(ijk)
    assert 5 < len(set(ref.tolist())) < len(ijk)
    assert same_partition(_components(ijk), ref)
    # blocks of 2: voxels join when their 2x2x2 blocks touch (gaps of up to 2 voxels bridged)
    assert same_partition(_components(ijk, 2), union_find_components(ijk // 2))


def catheter_like(scene):
    return bigmag_catheter(
        length_m=scene.length_m,
        body_radius_m=scene.body_radius_m,
        magnet_radius_m=scene.magnet_radius_m,
        magnet_length_m=scene.magnet_length_m,
    )


@pytest.mark.parametrize(
    ("kappa_per_m", "body_kept_min", "magnet_kept_min"), [(25.0, 0.98, 0.85), (65.0, 0.9, 0.65)]
)
def test_real_carving_of_the_rig_views(kappa_per_m, body_kept_min, magnet_kept_min):
    """Masks of a known catheter in the rig's two cameras, carved by the C++ carver. At 25 1/m
    (63 deg) and at 65 1/m (164 deg, where the returning branch's strips cross the first
    branch's and carve ghost blocks attached to the body) the tracked centerline trims the
    body's phantom to well under half of what the geodesic slab medians left, keeps the true
    body's voxels, and trims the magnet's phantom at the cost of some of its true voxels (its
    axis is continued from the body's end tangent; see the module docstring)."""
    rig = Rig.load(RIG)
    cams = [rig.cameras[n] for n in sorted(rig.cameras)]
    scene = synthetic_catheter_scene(cams, kappa_per_m=kappa_per_m, tau_per_m=5.0)
    grid = Grid(np.array([-0.015, -0.04, -0.04]), np.array([0.06, 0.04, 0.04]), 5e-4)
    carved = carve(scene.masks, cams, grid, rule="footprint")  # the phantom bounds: footprint hull
    cat = catheter_like(scene)
    C, P = scene.centerline_world, carved.points_world
    args = (C, cat.body_radius_m, cat.magnet_radius_m, cat.magnet_length_m, 0.87 * 5e-4)
    _, s = tube_distance(P, C)
    true, magnet = scene.inside(P), s >= cat.body_length_m

    def body_phantom(Q):  # the body short of the magnet's reach
        d, sq = tube_distance(Q, C)
        b = sq < cat.body_length_m - 3e-3
        return float(np.mean(d[b] > cat.body_radius_m + 0.87 * 5e-4))

    out = filter_cloud(carved, FilteringConfig(), T_world_base=T_WB, catheter=cat)
    geo = filter_cloud(
        carved, FilteringConfig(centerline_method="geodesic"), T_world_base=T_WB, catheter=cat
    )
    # voxel coordinates rounded from the points give the carver's components
    bare = filter_cloud(Cloud(P, 5e-4), FilteringConfig(), T_world_base=T_WB, catheter=cat)
    assert np.array_equal(bare.points_world, out.points_world)
    kept = cKDTree(out.points_world).query(P)[0] < 1e-12
    assert kept[true & ~magnet].mean() >= body_kept_min
    assert kept[true & magnet].mean() >= magnet_kept_min
    assert body_phantom(P) > 0.3
    assert body_phantom(out.points_world) < 0.6 * body_phantom(geo.points_world)
    assert phantom_fraction(out.points_world, *args) < 0.5 * phantom_fraction(P, *args)
    assert phantom_fraction(out.points_world, *args) < phantom_fraction(geo.points_world, *args)


@pytest.mark.parametrize("bend_deg,azimuth_deg", [(30.0, 0.0), (100.0, 40.0), (170.0, 75.0)])
@pytest.mark.parametrize("sections", [True, False])
def test_compiled_track_matches_numpy_reference(bend_deg, azimuth_deg, sections):
    # filter_cloud runs the numba track; the NumPy/cKDTree one (_track_centerline) is its
    # reference: the same centres on two-view hulls with ghost volume in the bend and stray
    # points, with the clean-section test and magnet sections or the kernel alone
    from pipeline.filtering import _track_centerline, _track_centerline_fast

    cat = bigmag_catheter()
    _s, _C, H = two_view_hull(bend_deg, azimuth_deg, cat)
    rng = np.random.default_rng(int(bend_deg))
    P = np.vstack([H, H[rng.integers(0, len(H), 60)] + rng.normal(0, 1.5e-3, (60, 3))])
    P = P[rng.permutation(len(P))]  # any order: the compiled one sorts, the tree does not care
    r_body, r_mag = cat.body_radius_m, cat.magnet_radius_m
    args = (
        P,
        np.zeros(3),
        T_WB[:3, 2].copy(),
        1e-3,
        r_body + VOXEL,
        0.35,
        cat.body_length_m,
        cat.length_m,
        (r_body + VOXEL / 2) * math.sqrt(2) + 2 * VOXEL if sections else 0.0,
        (max(r_mag, r_body) + VOXEL / 2) * math.sqrt(2) + 2 * VOXEL if sections else 0.0,
    )
    ref = _track_centerline(*args)
    got = _track_centerline_fast(*args)
    assert ref is not None and ref.shape[0] >= 20
    assert got is not None and got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


def test_compiled_track_none_without_points_at_the_base():
    from pipeline.filtering import _track_centerline, _track_centerline_fast

    P = np.random.default_rng(1).normal(0.03, 1e-3, (200, 3))
    args = (P, np.zeros(3), np.array([1.0, 0, 0]), 1e-3, 1.4e-3, 0.35, 0.045, 0.05, 2e-3, 4e-3)
    assert _track_centerline(*args) is None
    assert _track_centerline_fast(*args) is None


@pytest.mark.parametrize("seed", range(4))
def test_compiled_track_distance_matches_references(seed):
    # the compiled foot-point search against the cKDTree one it replaces and against the
    # dense-sample tube_distance, on a wavy track of ~1 mm steps
    from pipeline.filtering import _track_distance, _track_distance_fast

    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 0.05, 51)
    C = np.column_stack([t, 0.01 * np.sin(60 * t + seed), 0.005 * np.cos(40 * t)])
    C += rng.normal(0, 5e-5, C.shape)
    P = C[rng.integers(0, len(C), 3000)] + rng.normal(0, 2e-3, (3000, 3))
    d_ref, s_ref = _track_distance(P, C)
    d_nb, s_nb = _track_distance_fast(P, C)
    np.testing.assert_allclose(d_nb, d_ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(s_nb, s_ref, rtol=0, atol=1e-15)
    d_td, _ = tube_distance(P, C)
    near = d_td < 1.5e-3  # within the body: the foot lies on the segments at the nearest centre
    np.testing.assert_allclose(d_nb[near], d_td[near], rtol=0, atol=1e-12)


@pytest.mark.parametrize("block", [1, 2, 3])
def test_compiled_components_equal_ndimage_labels(block):
    # _components (compiled union-find) against scipy.ndimage.label on the dense box
    # (_components_dense): the same labels, numbered alike, with repeated voxels and an
    # offset grid
    from pipeline.filtering import _components_dense

    rng = np.random.default_rng(block)
    for _ in range(30):
        n, size = int(rng.integers(1, 2500)), int(rng.integers(2, 30))
        ijk = rng.integers(0, size, (n, 3)) + rng.integers(-40, 40, 3)
        np.testing.assert_array_equal(_components(ijk, block), _components_dense(ijk, block))
