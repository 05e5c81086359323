"""Property tests of camera geometry: distortion, projection, rays, epipolar geometry, triangulation."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from distmocap.geometry.camera import (
    Rig,
    distort_normalized,
    look_at,
    project_ideal,
    rays,
    rotation_matrices,
    rotation_vectors,
    undistort_normalized,
)
from distmocap.geometry.epipolar import (
    all_camera_pairs,
    fundamental_matrices,
    sampson_px,
    sampson_px_paired,
)
from distmocap.geometry.triangulate import rms_residual, triangulate, triangulate_pairs

SIZE = 2048
F_PX = 1000.0
PROPERTY = settings(max_examples=25, deadline=None, derandomize=True, database=None)
seeds = st.integers(min_value=0, max_value=2**32 - 1)

# realistic OpenCV (k1, k2, p1, p2, k3) for a 2048 px, f = 1000 px camera (invertible over the
# whole image, corners included)
DISTORTIONS = {
    "none": (0.0, 0.0, 0.0, 0.0, 0.0),
    "barrel_strong": (-0.3, 0.1, 0.0, 0.0, 0.0),
    "barrel_k3_tangential": (-0.3, 0.12, 0.001, -0.0008, -0.015),
    "barrel_wide": (-0.28, 0.07, 0.0005, 0.0003, 0.0),
    "barrel_mild": (-0.05, 0.01, 0.003, -0.002, 0.0),
    "pincushion": (0.1, 0.02, 0.0, 0.0, 0.0),
    "pincushion_tangential": (0.2, -0.02, 0.002, 0.001, 0.005),
}


def intrinsics(n, rng=None):
    """(n, 3, 3) intrinsics near f = 1000 px, principal point near the image centre."""
    K = np.tile(np.array([[F_PX, 0.0, SIZE / 2], [0.0, F_PX, SIZE / 2], [0.0, 0.0, 1.0]]),
                (n, 1, 1))
    if rng is not None:
        K[:, 0, 0] *= rng.uniform(0.9, 1.1, n)
        K[:, 1, 1] = K[:, 0, 0] * rng.uniform(0.98, 1.02, n)
        K[:, :2, 2] += rng.uniform(-20, 20, (n, 2))
        K[:, 0, 1] = rng.uniform(-0.5, 0.5, n)
    return K


def ceiling_rig(rng, n_cameras, dist=None):
    """Cameras on a ceiling ring (4-6 m) looking at random targets near the floor centre."""
    # evenly spread around the ring (jittered) so that no two cameras are nearly coincident
    angle = (np.arange(n_cameras) + rng.uniform(-0.3, 0.3, n_cameras)) * 2 * np.pi / n_cameras
    radius = rng.uniform(3.0, 6.0, n_cameras)
    pos = np.stack([radius * np.cos(angle), radius * np.sin(angle),
                    rng.uniform(4.0, 6.0, n_cameras)], axis=1)
    target = np.concatenate([rng.uniform(-0.5, 0.5, (n_cameras, 2)),
                             rng.uniform(0.0, 1.0, (n_cameras, 1))], axis=1)
    R, t = look_at(pos, target)
    dist = np.zeros((n_cameras, 5)) if dist is None else np.broadcast_to(dist, (n_cameras, 5))
    return Rig(tuple(f"cam{i}" for i in range(n_cameras)), np.full((n_cameras, 2), SIZE),
               intrinsics(n_cameras, rng), dist, R, t)


def volume_points(rng, n):
    """Points in a 2 x 2 x 2 m volume seen by every camera of `ceiling_rig`."""
    return np.concatenate([rng.uniform(-1, 1, (n, 2)), rng.uniform(0, 2, (n, 1))], axis=1)


def csr_rays(rng, rig, X, n_min=2, n_max=10):
    """Each point seen by a random subset of 2..10 cameras: CSR rays of ideal pixels."""
    uv, depth = rig.project(X, distorted=False)
    assert np.all(depth > 0)
    counts = rng.integers(n_min, n_max + 1, len(X))
    cams = [rng.choice(rig.n_cameras, k, replace=False) for k in counts]
    ray_cam = np.concatenate(cams)
    point = np.repeat(np.arange(len(X)), counts)
    ray_ptr = np.concatenate([[0], np.cumsum(counts)])
    return ray_ptr, ray_cam, uv[ray_cam, point], counts


def image_grid(step=16):
    g = np.linspace(0, SIZE, SIZE // step + 1)
    return np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)


def golden_rig():
    """K = I; camera a at the origin, camera b with R = I, t = (1, 0, 0)."""
    return Rig(("a", "b"), np.full((2, 2), SIZE), np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 5)),
               np.tile(np.eye(3), (2, 1, 1)), np.array([[0.0, 0, 0], [1.0, 0, 0]]))


def read_only(*arrays):
    out = []
    for a in arrays:
        a = np.array(a, dtype=float)
        a.setflags(write=False)
        out.append(a)
    return out


# --------------------------------------------------------------------------------------------
# distortion


@pytest.mark.parametrize("name", sorted(DISTORTIONS))
def test_distortion_round_trip_whole_image(name):
    dist = np.array(DISTORTIONS[name])
    rig = Rig(("c",), [[SIZE, SIZE]], intrinsics(1), dist[None], np.eye(3)[None], np.zeros((1, 3)))
    grid = image_grid()
    assert [0, 0] in grid.tolist() and [SIZE, SIZE] in grid.tolist()
    cam = np.zeros(len(grid), dtype=int)
    # distorted pixels (what the camera reports) -> ideal -> distorted
    ideal = rig.undistort(cam, grid)
    assert np.all(np.isfinite(ideal))
    np.testing.assert_allclose(rig.distort(cam, ideal), grid, rtol=0, atol=1e-6)
    # ideal pixels over the whole image -> distorted -> ideal
    distorted = rig.distort(cam, grid)
    np.testing.assert_allclose(rig.undistort(cam, distorted), grid, rtol=0, atol=1e-6)
    if name != "none":
        # the lens really moves the corners (the test is not trivially an identity)
        assert np.abs(ideal - grid).max() > 50


def test_distortion_round_trip_per_camera_coefficients():
    """Each centroid uses the K and dist of its own camera."""
    names = sorted(DISTORTIONS)
    C = len(names)
    rng = np.random.default_rng(3)
    rig = Rig(tuple(names), np.full((C, 2), SIZE), intrinsics(C, rng),
              np.array([DISTORTIONS[n] for n in names]), np.tile(np.eye(3), (C, 1, 1)),
              np.zeros((C, 3)))
    uv = rng.uniform(0, SIZE, (500, 2))
    cam = rng.integers(0, C, 500)
    back = rig.distort(cam, rig.undistort(cam, uv))
    np.testing.assert_allclose(back, uv, rtol=0, atol=1e-6)
    one_by_one = np.concatenate([rig.undistort(cam[i:i + 1], uv[i:i + 1]) for i in range(20)])
    np.testing.assert_allclose(rig.undistort(cam[:20], uv[:20]), one_by_one, rtol=0, atol=1e-9)


@PROPERTY
@given(seed=seeds)
def test_distortion_round_trip_random_coefficients(seed):
    rng = np.random.default_rng(seed)
    dist = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-0.05, 0.1), rng.uniform(-2e-3, 2e-3),
                     rng.uniform(-2e-3, 2e-3), rng.uniform(-0.01, 0.01)])
    xn = rng.uniform(-0.6, 0.6, (400, 2))
    np.testing.assert_allclose(undistort_normalized(distort_normalized(xn, dist), dist), xn,
                               rtol=0, atol=1e-9)  # 1e-6 px at f = 1000 px


def test_undistort_gives_nan_where_the_lens_folds_over():
    """Barrel k1 without a compensating k2 has no inverse at the image corners: NaN, not garbage."""
    dist = np.array([-0.3, 0.0, 0.0, 0.0, 0.0])
    # r (1 + k1 r^2) peaks at r = 1/sqrt(0.9): distorted radii above ~0.703 have no inverse
    xd = np.array([[-1.024, -1.024], [0.0, -1.024], [0.3, 0.3], [0.0, 0.0]])
    xn = undistort_normalized(xd, dist)
    assert np.all(np.isnan(xn[:2]))
    np.testing.assert_allclose(distort_normalized(xn[2:], dist), xd[2:], atol=1e-12)


# --------------------------------------------------------------------------------------------
# cameras, projection, rays


@PROPERTY
@given(seed=seeds)
def test_look_at_and_projection_conventions(seed):
    rng = np.random.default_rng(seed)
    rig = ceiling_rig(rng, 6)
    R = rig.R
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.tile(np.eye(3), (6, 1, 1)),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(rotation_matrices(rotation_vectors(R)), R, atol=1e-12)
    # the camera looks at its target: a point on the optical axis projects to the principal point
    on_axis = rig.centers + 3.0 * rig.axes
    for c in range(6):
        uv, depth = rig.project(on_axis[c:c + 1], cams=[c], distorted=False)
        np.testing.assert_allclose(uv[0, 0], rig.K[c, :2, 2], atol=1e-9)
        np.testing.assert_allclose(depth[0, 0], 3.0, atol=1e-12)
    # v points down: a point raised along world z appears higher up in the image (smaller v)
    X = volume_points(rng, 50)
    uv_low, _ = rig.project(X, distorted=False)
    uv_high, _ = rig.project(X + [0, 0, 0.05], distorted=False)
    assert np.all(uv_high[..., 1] < uv_low[..., 1])


@PROPERTY
@given(seed=seeds)
def test_projection_paths_agree(seed):
    rng = np.random.default_rng(seed)
    rig = ceiling_rig(rng, 5, dist=DISTORTIONS["barrel_k3_tangential"])
    X = volume_points(rng, 40)
    uv_ideal, depth = rig.project(X, distorted=False)
    assert np.all(depth > 0)
    np.testing.assert_allclose(project_ideal(X[None], rig.P[:, None]), uv_ideal, atol=1e-9)
    uv_dist, _ = rig.project(X, distorted=True)
    cam = np.repeat(np.arange(5), len(X))
    np.testing.assert_allclose(rig.distort(cam, uv_ideal.reshape(-1, 2)), uv_dist.reshape(-1, 2),
                               atol=1e-9)
    np.testing.assert_allclose(rig.undistort(cam, uv_dist.reshape(-1, 2)),
                               uv_ideal.reshape(-1, 2), atol=1e-6)
    # behind the camera: NaN pixels, negative depth
    behind = rig.centers[0] - 2.0 * rig.axes[0]
    uv_b, depth_b = rig.project(behind[None], cams=[0])
    assert np.all(np.isnan(uv_b)) and depth_b[0, 0] < 0


@PROPERTY
@given(seed=seeds)
def test_world_point_lies_on_its_ray(seed):
    rng = np.random.default_rng(seed)
    rig = ceiling_rig(rng, 8)
    X = volume_points(rng, 30)
    uv, _ = rig.project(X, distorted=False)
    cam = np.repeat(np.arange(8), len(X))
    origin, direction = rays(rig, cam, uv.reshape(-1, 2))
    Xr = np.tile(X, (8, 1))
    np.testing.assert_allclose(np.linalg.norm(direction, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(origin, rig.centers[cam], atol=1e-12)
    along = np.einsum("ki,ki->k", Xr - origin, direction)
    assert np.all(along > 0)  # in front of the camera, not behind
    off = Xr - origin - along[:, None] * direction
    assert np.linalg.norm(off, axis=1).max() < 1e-9


# --------------------------------------------------------------------------------------------
# epipolar geometry


def test_sampson_golden_case():
    """H&Z 11.9 with no extra factor: F = [t]x R for R = I, t = (1, 0, 0), K = I."""
    x1 = np.array([[0.0, 0.0]])
    x2 = np.array([[2.0, 0.0], [2.0, 1.0], [2.0, 2.0]])
    expected = np.array([0.0, 0.5, 2.0])
    F = fundamental_matrices(golden_rig(), [[0, 1]])[0]
    E = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # [t]x
    np.testing.assert_allclose(F, E / np.linalg.norm(E), atol=1e-15)
    for Fm in (F, E, -3.0 * E):  # the scale (and sign) of F does not matter
        np.testing.assert_allclose(sampson_px(Fm, x1, x2)[0] ** 2, expected, atol=1e-12)
        np.testing.assert_allclose(sampson_px_paired(Fm, np.repeat(x1, 3, 0), x2) ** 2, expected,
                                   atol=1e-12)
    # the pair the other way round: F^T and swapped points give the same distances
    F_ba = fundamental_matrices(golden_rig(), [[1, 0]])[0]
    np.testing.assert_allclose(sampson_px(F_ba, x2, x1)[:, 0] ** 2, expected, atol=1e-12)


@PROPERTY
@given(seed=seeds)
def test_fundamental_matrix_consistency(seed):
    rng = np.random.default_rng(seed)
    rig = ceiling_rig(rng, 6)
    pairs = all_camera_pairs(6)
    F_ab = fundamental_matrices(rig, pairs)
    F_ba = fundamental_matrices(rig, pairs[:, ::-1])
    np.testing.assert_allclose(F_ba, F_ab.transpose(0, 2, 1), atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(F_ab, axis=(1, 2)), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(F_ab), 0.0, atol=1e-12)  # rank 2
    # x_b^T F x_a = 0 for the images of one world point, with F = K_b^-T [t]x R K_a^-1
    X = volume_points(rng, 20)
    uv, _ = rig.project(X, distorted=False)
    h = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], axis=2)
    for (a, b), F in zip(pairs, F_ab):
        residual = np.einsum("ni,ij,nj->n", h[b], F, h[a])
        assert np.abs(residual).max() < 1e-9
        # the epipole of camera a in image b (centre of a projected into b) is F's left null vector
        e_b = rig.P[b] @ np.append(rig.centers[a], 1.0)
        assert np.linalg.norm(e_b @ F) < 1e-9 * np.linalg.norm(e_b)
    # vectorized over pairs == one pair at a time
    single = np.concatenate([fundamental_matrices(rig, p[None]) for p in pairs])
    np.testing.assert_allclose(single, F_ab, atol=1e-15)


@PROPERTY
@given(seed=seeds)
def test_sampson_true_pairs_zero_wrong_pairs_large(seed):
    rng = np.random.default_rng(seed)
    rig = ceiling_rig(rng, 4)
    X = volume_points(rng, 30)
    uv, _ = rig.project(X, distorted=False)
    pairs = all_camera_pairs(4)
    Fs = fundamental_matrices(rig, pairs)
    for (a, b), F in zip(pairs, Fs):
        d = sampson_px(F, uv[a], uv[b])
        assert d.shape == (30, 30)
        assert np.abs(np.diag(d)).max() < 1e-6
        wrong = d[~np.eye(30, dtype=bool)]
        assert np.median(wrong) > 20.0
        assert np.mean(wrong > 3.0) > 0.8
        # elementwise version == the diagonal, and == the batched call
        np.testing.assert_allclose(sampson_px_paired(F, uv[a], uv[b]), np.diag(d), atol=1e-9)
        perm = rng.permutation(30)
        np.testing.assert_allclose(sampson_px_paired(np.tile(F, (30, 1, 1)), uv[a], uv[b][perm]),
                                   d[np.arange(30), perm], rtol=1e-9, atol=1e-9)
    batched = sampson_px(Fs, uv[pairs[:, 0]], uv[pairs[:, 1]])
    for k, (a, b) in enumerate(pairs):
        np.testing.assert_allclose(batched[k], sampson_px(Fs[k], uv[a], uv[b]), rtol=1e-12)


def test_sampson_approximates_two_view_reprojection_error():
    """Sampson d**2 is the first-order sum of squared reprojection errors of the best 3D point."""
    rng = np.random.default_rng(11)
    rig = ceiling_rig(rng, 6)
    X = volume_points(rng, 2000)
    ray_ptr, ray_cam, uv, _ = csr_rays(rng, rig, X, 2, 2)
    uv = uv + rng.normal(0, 0.5, uv.shape)
    _, residual = triangulate(rig.P, ray_ptr, ray_cam, uv, refine=5)
    F = fundamental_matrices(rig, ray_cam.reshape(-1, 2))
    d = sampson_px_paired(F, uv[0::2], uv[1::2])
    ratio = d ** 2 / (residual ** 2).reshape(-1, 2).sum(axis=1)
    assert 0.98 < np.median(ratio) < 1.01
    assert np.percentile(ratio, 1) > 0.9


def test_sampson_empty_and_degenerate():
    F = fundamental_matrices(golden_rig(), [[0, 1]])[0]
    assert sampson_px(F, np.zeros((0, 2)), np.ones((4, 2))).shape == (0, 4)
    assert sampson_px(F, np.ones((3, 2)), np.zeros((0, 2))).shape == (3, 0)
    assert sampson_px(F, np.zeros((0, 2)), np.zeros((0, 2))).shape == (0, 0)
    assert sampson_px_paired(F, np.zeros((0, 2)), np.zeros((0, 2))).shape == (0,)
    assert fundamental_matrices(golden_rig(), np.zeros((0, 2), dtype=int)).shape == (0, 3, 3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # same camera twice: no baseline, F = 0, NaN distances
        F0 = fundamental_matrices(golden_rig(), [[0, 0]])[0]
        assert np.all(F0 == 0)
        assert np.all(np.isnan(sampson_px(F0, np.ones((2, 2)), np.ones((3, 2)))))
        # both points at their epipoles: 0 / 0 = NaN (F with both epipoles at the origin)
        Fe = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        d = sampson_px(Fe, [[0.0, 0.0]], [[0.0, 0.0], [1.0, 1.0]])
        assert np.isnan(d[0, 0]) and d[0, 1] == 0.0
        np.testing.assert_array_equal(np.isnan(sampson_px_paired(Fe, [[0.0, 0], [0, 0]],
                                                                 [[0.0, 0], [1, 1]])),
                                      [True, False])
        # a zero denominator with a non-zero numerator: inf
        Finf = np.diag([0.0, 0.0, 1.0])
        assert np.isposinf(sampson_px(Finf, [[1.0, 2.0]], [[3.0, 4.0]])[0, 0])
        assert np.isposinf(sampson_px_paired(Finf, [[1.0, 2.0]], [[3.0, 4.0]])[0])
        rng = np.random.default_rng(5)
        Fp = fundamental_matrices(ceiling_rig(rng, 2), [[0, 1]])[0]
        # NaN centroids give NaN, the others are unaffected
        d = sampson_px(Fp, [[np.nan, 1.0], [100.0, 200.0]], [[300.0, 400.0]])
        assert np.isnan(d[0, 0]) and np.isfinite(d[1, 0])


def test_all_camera_pairs():
    p = all_camera_pairs(5)
    assert p.shape == (10, 2) and np.issubdtype(p.dtype, np.integer)
    assert np.all(p[:, 0] < p[:, 1])
    assert len({tuple(r) for r in p}) == 10
    assert all_camera_pairs(1).shape == (0, 2)
    assert all_camera_pairs(0).shape == (0, 2)
    with pytest.raises(ValueError):
        all_camera_pairs(-1)


# --------------------------------------------------------------------------------------------
# triangulation


@PROPERTY
@given(seed=seeds)
def test_triangulate_round_trip_mixed_ray_counts(seed):
    rng = np.random.default_rng(seed)
    rig = ceiling_rig(rng, 12)
    X = volume_points(rng, 60)
    ray_ptr, ray_cam, uv, counts = csr_rays(rng, rig, X)
    assert counts.min() < counts.max()  # mixed counts in one batch
    for refine in (0, 1, 3):
        Xe, residual = triangulate(rig.P, ray_ptr, ray_cam, uv, refine=refine)
        assert Xe.shape == (60, 3) and residual.shape == (len(ray_cam),)
        assert np.abs(Xe - X).max() < 1e-6
        assert residual.max() < 1e-6
    # one point at a time gives the same answer (no coupling between points in the batch)
    for h in range(5):
        r = slice(ray_ptr[h], ray_ptr[h + 1])
        Xh, _ = triangulate(rig.P, [0, counts[h]], ray_cam[r], uv[r])
        np.testing.assert_allclose(Xh[0], Xe[h], atol=1e-9)


@PROPERTY
@given(seed=seeds)
def test_triangulate_with_noise_residual_of_order_sigma(seed):
    rng = np.random.default_rng(seed)
    rig = ceiling_rig(rng, 12)
    X = volume_points(rng, 400)
    ray_ptr, ray_cam, uv, counts = csr_rays(rng, rig, X)
    sigma = 0.4
    uv = uv + rng.normal(0, sigma, uv.shape)
    Xe, residual = triangulate(rig.P, ray_ptr, ray_cam, uv)
    assert np.all(np.isfinite(Xe))
    # least squares with 2n observations and 3 unknowns: E[sum r^2] = (2n - 3) sigma^2
    ratio = np.sum(residual ** 2) / (sigma ** 2 * np.sum(2 * counts - 3))
    assert 0.8 < ratio < 1.25
    rms = rms_residual(residual, ray_ptr)
    assert 0.3 * sigma < np.median(rms) < 2.0 * sigma
    # the 3D error is small: 0.4 px at f = 1000 px and ~5 m is ~2 mm per ray
    assert np.median(np.linalg.norm(Xe - X, axis=1)) < 0.005


def test_refinement_lowers_the_reprojection_error():
    rng = np.random.default_rng(7)
    rig = ceiling_rig(rng, 12)
    X = volume_points(rng, 2000)
    ray_ptr, ray_cam, uv, _ = csr_rays(rng, rig, X, 3, 10)
    uv = uv + rng.normal(0, 0.5, uv.shape)
    _, r0 = triangulate(rig.P, ray_ptr, ray_cam, uv, refine=0)
    _, r2 = triangulate(rig.P, ray_ptr, ray_cam, uv, refine=2)
    assert np.sum(r2 ** 2) < np.sum(r0 ** 2)


@PROPERTY
@given(seed=seeds)
def test_triangulate_pairs_matches_triangulate(seed):
    rng = np.random.default_rng(seed)
    rig = ceiling_rig(rng, 8)
    X = volume_points(rng, 100)
    ray_ptr, ray_cam, uv, _ = csr_rays(rng, rig, X, 2, 2)
    uv = uv + rng.normal(0, 0.3, uv.shape)
    a, b = ray_cam[0::2], ray_cam[1::2]
    for refine in (0, 1):
        Xe, _ = triangulate(rig.P, ray_ptr, ray_cam, uv, refine=refine)
        Xp = triangulate_pairs(rig.P[a], uv[0::2], rig.P[b], uv[1::2], refine=refine)
        np.testing.assert_allclose(Xp, Xe, rtol=0, atol=1e-12)
    exact, _ = rig.project(X, distorted=False)
    Xp = triangulate_pairs(rig.P[a], exact[a, np.arange(100)], rig.P[b], exact[b, np.arange(100)])
    assert np.abs(Xp - X).max() < 1e-6


def test_triangulate_degenerate_points_give_nan():
    rng = np.random.default_rng(2)
    rig = ceiling_rig(rng, 6)
    X = volume_points(rng, 3)
    uv, _ = rig.project(X, distorted=False)
    above = rig.centers[[0, 1]].mean(axis=0) + [0.0, 0.0, 3.0]  # behind both cameras
    h = np.einsum("cij,j->ci", rig.P[[0, 1]], np.append(above, 1.0))
    uv_above = h[:, :2] / h[:, 2:]
    # a point seen through a camera at a slight tilt from the first ray: 0.5 degree apart
    d = rig.axes[0]
    e = np.cross(d, [1.0, 0, 0])
    e /= np.linalg.norm(e)
    twin = rig.P[0].copy()
    shift = 0.04 * e  # 4 cm baseline at 4.6 m: ~0.5 degree
    twin[:, 3] -= twin[:, :3] @ shift
    P = np.concatenate([rig.P, twin[None]])
    target = rig.centers[0] + 4.6 * d
    uv_t = project_ideal(target, P[[0, 6]])
    groups = [
        ([0], uv[0, [0]]),                             # one ray
        ([], np.zeros((0, 2))),                        # no ray at all
        ([2, 2], uv[2, [1, 1]]),                       # the same ray twice: parallel
        ([0, 1], uv_above),                            # intersection behind the cameras
        ([0, 6], uv_t),                                # near-parallel: 0.5 degree
        ([1, 2, 3], np.array([uv[1, 2], [np.nan, 5.0], uv[3, 2]])),  # a NaN centroid
        ([0, 1, 2, 3], uv[[0, 1, 2, 3], 2]),           # a good point among the bad ones
    ]
    counts = [len(g[0]) for g in groups]
    ray_ptr = np.concatenate([[0], np.cumsum(counts)])
    ray_cam = np.concatenate([np.asarray(g[0], dtype=int) for g in groups])
    ray_uv = np.concatenate([g[1] for g in groups])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Xe, residual = triangulate(P, ray_ptr, ray_cam, ray_uv)
        rms = rms_residual(residual, ray_ptr)
    assert np.all(np.isnan(Xe[:6])) and np.all(np.isnan(residual[:ray_ptr[6]]))
    assert np.all(np.isnan(rms[:6]))
    np.testing.assert_allclose(Xe[6], X[2], atol=1e-6)
    assert np.all(residual[ray_ptr[6]:] < 1e-6)
    # the near-parallel pair is fine with a looser angle limit
    Xt, _ = triangulate(P, [0, 2], [0, 6], uv_t, min_angle_deg=0.1)
    np.testing.assert_allclose(Xt[0], target, atol=1e-6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.all(np.isnan(triangulate_pairs(P[[0]], uv_t[:1], P[[6]], uv_t[1:])))
        assert np.all(np.isnan(triangulate_pairs(P[[2]], uv[2, [1]], P[[2]], uv[2, [1]])))
        # a singular camera matrix gives NaN, not LinAlgError
        bad = np.zeros((1, 3, 4))
        assert np.all(np.isnan(triangulate(np.concatenate([rig.P, bad]), [0, 2], [0, 6],
                                           uv[[0, 1], 0])[0]))


def test_triangulate_empty_batches():
    rig = ceiling_rig(np.random.default_rng(0), 3)
    X, residual = triangulate(rig.P, [0], np.zeros(0, dtype=int), np.zeros((0, 2)))
    assert X.shape == (0, 3) and residual.shape == (0,)
    X, residual = triangulate(rig.P, [0, 0, 0], [], np.zeros((0, 2)))
    assert X.shape == (2, 3) and np.all(np.isnan(X)) and residual.shape == (0,)
    assert triangulate_pairs(np.zeros((0, 3, 4)), np.zeros((0, 2)), np.zeros((0, 3, 4)),
                             np.zeros((0, 2))).shape == (0, 3)
    assert rms_residual(np.zeros(0), [0]).shape == (0,)


def test_rms_residual():
    rms = rms_residual([3.0, 4.0, 1.0, 2.0, 2.0, 2.0], [0, 2, 2, 3, 6])
    np.testing.assert_allclose(rms[[0, 2, 3]], [np.sqrt(12.5), 1.0, 2.0])
    assert np.isnan(rms[1])


def test_kernels_do_not_modify_inputs():
    rng = np.random.default_rng(4)
    rig = ceiling_rig(rng, 5)
    X = volume_points(rng, 20)
    ray_ptr, ray_cam, uv, _ = csr_rays(rng, rig, X, 2, 5)
    uv_a, uv_b, P = read_only(uv[:20], uv[20:40], rig.P)
    ray_uv, = read_only(uv)
    F = fundamental_matrices(rig, all_camera_pairs(5))
    F.setflags(write=False)
    sampson_px(F[0], uv_a, uv_b)
    sampson_px_paired(F[0], uv_a, uv_b)
    triangulate(P, ray_ptr, ray_cam, ray_uv, refine=2)
    triangulate_pairs(np.broadcast_to(P[0], (20, 3, 4)), uv_a, np.broadcast_to(P[1], (20, 3, 4)),
                      uv_b)


@pytest.mark.parametrize("call", [
    lambda r: sampson_px(np.eye(2), np.zeros((3, 2)), np.zeros((3, 2))),
    lambda r: sampson_px(np.eye(3), np.zeros((3,)), np.zeros((3, 2))),
    lambda r: sampson_px(np.eye(3), np.zeros((3, 2)), np.zeros((3, 3))),
    lambda r: sampson_px_paired(np.eye(3), np.zeros((3, 2)), np.zeros((4, 2))),
    lambda r: sampson_px_paired(np.zeros((2, 3, 3)), np.zeros((3, 2)), np.zeros((3, 2))),
    lambda r: sampson_px_paired(np.eye(3), np.zeros((3, 3)), np.zeros((3, 3))),
    lambda r: fundamental_matrices(r, np.zeros((3, 3), dtype=int)),
    lambda r: fundamental_matrices(r, np.zeros((3, 2))),
    lambda r: fundamental_matrices(r, [[0, 3]]),
    lambda r: triangulate(r.P[0], [0, 2], [0, 1], np.zeros((2, 2))),
    lambda r: triangulate(r.P, [0, 2], [0, 1], np.zeros((2, 3))),
    lambda r: triangulate(r.P, [0, 3], [0, 1], np.zeros((2, 2))),
    lambda r: triangulate(r.P, [1, 2], [0, 1], np.zeros((2, 2))),
    lambda r: triangulate(r.P, [0, 2, 1, 2], [0, 1], np.zeros((2, 2))),
    lambda r: triangulate(r.P, [0, 2], [0, 3], np.zeros((2, 2))),
    lambda r: triangulate(r.P, [0, 2], [0.0, 1.0], np.zeros((2, 2))),
    lambda r: triangulate(r.P, [0, 2], [0, 1], np.zeros((2, 2)), refine=-1),
    lambda r: triangulate_pairs(r.P[:2], np.zeros((2, 2)), r.P[:1], np.zeros((1, 2))),
    lambda r: triangulate_pairs(r.P[:2], np.zeros((3, 2)), r.P[:2], np.zeros((2, 2))),
    lambda r: triangulate_pairs(r.P[:2, :2], np.zeros((2, 2)), r.P[:2, :2], np.zeros((2, 2))),
    lambda r: rms_residual(np.zeros(3), [0, 2]),
    lambda r: rms_residual(np.zeros((3, 1)), [0, 3]),
])
def test_shape_errors_raise_value_error(call):
    rig = ceiling_rig(np.random.default_rng(0), 3)
    with pytest.raises(ValueError):
        call(rig)


@pytest.mark.parametrize("seed", [0, 1])
def test_triangulate_dropping_equals_dropping_one_point_at_a_time(seed):
    """Per point: drop the worst ray while it is an outlier (or the fit fails its limit) and
    triangulate again — exactly what a loop over `triangulate` of single points does."""
    from distmocap.geometry.triangulate import triangulate_dropping

    rng = np.random.default_rng(seed)
    rig = ceiling_rig(rng, 12)
    X = volume_points(rng, 40)
    ray_ptr, ray_cam, uv, counts = csr_rays(rng, rig, X)
    uv = uv + rng.normal(0, 0.3, uv.shape)
    wrong = rng.random(len(uv)) < 0.15
    uv[wrong] += rng.normal(0, 6.0, (wrong.sum(), 2))  # outlier rays
    fit_limit = 0.3 ** 2 * np.arange(1, 3 * counts.max() + 3, 2.0)
    for limit in (None, fit_limit):
        Xd, res, keep = triangulate_dropping(rig.P, ray_ptr, ray_cam, uv, 2.0, 3, limit)
        assert (~keep).any()
        for h in range(len(X)):
            rays = list(range(ray_ptr[h], ray_ptr[h + 1]))
            for _ in range(3):
                Xh, rh = triangulate(rig.P, [0, len(rays)], ray_cam[rays], uv[rays])
                worst = int(np.argmax(np.where(np.isfinite(rh), rh, np.inf)))
                bad = rh[worst] > 2.0 and len(rays) > 2
                if limit is not None and len(rays) > 3:
                    bad |= np.sum(rh ** 2) > limit[len(rays)] * (1 + 1e-12)
                if not bad:
                    break
                rays.pop(worst)
            Xh, rh = triangulate(rig.P, [0, len(rays)], ray_cam[rays], uv[rays])
            assert np.flatnonzero(keep[ray_ptr[h]:ray_ptr[h + 1]]).tolist() == \
                [r - ray_ptr[h] for r in rays]
            np.testing.assert_array_equal(Xd[h], Xh[0])
            np.testing.assert_array_equal(res[rays], rh)


def test_conditioning_test_matches_eigenvalues_near_the_limit():
    """The shortcut of the conditioning test never changes its outcome: normal matrices of ray
    bundles with angles around the limit, against numpy's eigenvalues."""
    from distmocap.geometry.triangulate import rcond_for_angle, _well_conditioned

    rng = np.random.default_rng(7)
    rcond = rcond_for_angle(1.0)
    seen = set()
    for _ in range(3000):
        n = rng.integers(2, 6)
        axis = rng.normal(size=3)
        spread = np.radians(rng.uniform(0.2, 8.0))
        d = axis / np.linalg.norm(axis) + rng.normal(0, spread, (n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        A = sum(np.eye(3) - np.outer(v, v) for v in d)
        lam = np.linalg.eigvalsh(A)
        ratio = lam[0] / lam[-1]
        if abs(ratio - rcond) < 1e-6 * rcond:
            continue
        got = _well_conditioned(A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2], rcond)
        assert got == (ratio > rcond)
        seen.add(bool(got))
    assert seen == {True, False}
