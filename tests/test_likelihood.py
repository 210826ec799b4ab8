"""The likelihood's building blocks: matching, invariances, the robust mixture, resampling."""

import numpy as np
from conftest import KITTI

from popup.estimators.likelihood import line_residuals, robust_loglik
from popup.estimators.resampling import effective_sample_size, systematic_resample
from popup.geometry import EDGES, Dimensions, project_cuboid
from popup.kitti import read_kitti_calib

DIMS = Dimensions(4.2, 1.7, 1.5)
CAM = read_kitti_calib(KITTI / "calib" / "0000.txt").camera


def _state(n=1):
    return [np.full(n, v) for v in (2.0, 1.6, 18.0, 0.7)]


def test_lines_on_projected_edges_have_zero_residual_in_either_direction():
    x, y, z, yaw = _state()
    px = project_cuboid(x, y, z, yaw, DIMS, CAM.f, CAM.cx, CAM.cy)[0]
    points = np.array([px[EDGES[0, 1]], px[EDGES[1, 2]][::-1], px[EDGES[2, 3]]])
    r2, dlen = line_residuals(x, y, z, yaw, CAM.f, DIMS, CAM.cx, CAM.cy, points, np.array([0, 1, 2]))
    np.testing.assert_allclose(r2, 0.0, atol=1e-18)
    np.testing.assert_allclose(dlen, 0.0, atol=1e-9)


def test_a_symmetric_box_looks_the_same_turned_by_pi():
    rng = np.random.default_rng(0)
    points = rng.uniform([400, 150], [800, 300], (9, 2, 2))
    entries = np.repeat([0, 1, 2], 3)
    x, y, z, yaw = (rng.uniform(lo, hi, 500) for lo, hi in ((-8, 8), (1, 2), (8, 40), (-3, 3)))
    a = line_residuals(x, y, z, yaw, CAM.f, DIMS, CAM.cx, CAM.cy, points, entries)
    b = line_residuals(x, y, z, yaw + np.pi, CAM.f, DIMS, CAM.cx, CAM.cy, points, entries)
    np.testing.assert_allclose(a[0], b[0], rtol=1e-9)
    np.testing.assert_allclose(a[1], b[1], rtol=1e-9, atol=1e-9)
    no_lengths = line_residuals(x, y, z, yaw, CAM.f, DIMS, CAM.cx, CAM.cy, points, entries, lengths=False)
    np.testing.assert_array_equal(no_lengths[0], a[0])
    assert no_lengths[1] is None


def test_robust_loglik_is_the_two_gaussian_mixture():
    r2 = np.random.default_rng(1).exponential(800.0, (200, 7))
    sigma, eps, wide = 8.0, 0.15, 60.0
    inlier = np.log1p(-eps) - 0.5 * r2 / sigma**2 - 2 * np.log(2 * np.pi * sigma**2)
    outlier = np.log(eps) - 0.5 * r2 / wide**2 - 2 * np.log(2 * np.pi * wide**2)
    np.testing.assert_allclose(robust_loglik(r2, sigma, eps, wide), np.logaddexp(inlier, outlier).sum(1), rtol=1e-12)
    # One gross line costs at most what the wide component charges, not a Gaussian's r2 / 2 sigma^2.
    gross = np.zeros((1, 7))
    gross[0, 0] = 1e4
    assert robust_loglik(np.zeros((1, 7)), sigma, eps, wide) - robust_loglik(gross, sigma, eps, wide) < 20.0


def test_systematic_resampling_keeps_the_weights():
    rng = np.random.default_rng(2)
    w = rng.random(1000) ** 4
    idx = systematic_resample(np.log(w), rng)
    counts = np.bincount(idx, minlength=1000)
    np.testing.assert_array_less(np.abs(counts - 1000 * w / w.sum()), 1.0 + 1e-9)
    assert effective_sample_size(np.zeros(50)) == 50.0



def test_shrunk_roughening_keeps_a_static_position_spread_and_plain_roughening_widens_it():
    """Liu and West's shrinkage: after resampling and jitter the position's weighted mean and spread are the
    cloud's (a parked car's position is a static parameter), where plain roughening widens the spread by
    ``1 + h^2`` (8% in variance at 20,000 particles) at every resampling.  The yaw, which can hold two
    modes, is roughened plainly either way."""
    from popup.estimators.pf import YAW, Cloud, Z, roughened_resample

    rng = np.random.default_rng(4)
    n = 20_000
    p = np.vstack([rng.normal(0, 1.0, n), rng.normal(1.6, 0.1, n), rng.normal(40.0, 3.0, n),
                   rng.normal(0, 2.0, (3, n)), rng.uniform(1.0, 2.0, n)])
    log_w = -0.5 * ((p[Z] - 41.0) / 4.0) ** 2  # weighted: z's mean 40.36 m, std 2.40 m
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    z_mean, z_var = w @ p[Z], w @ (p[Z] - w @ p[Z]) ** 2
    cloud = Cloud(p, np.full(n, 720.0), log_w)
    h2 = (4.0 / (n * 6)) ** (1.0 / 4)
    shrunk = roughened_resample(cloud, np.random.default_rng(5), shrinkage=True).p
    plain = roughened_resample(cloud, np.random.default_rng(5)).p
    assert abs(shrunk[Z].mean() - z_mean) < 0.03  # [m]; the resampling's own noise is ~0.02
    assert abs(shrunk[Z].var() / z_var - 1.0) < 0.03
    assert abs(plain[Z].var() / z_var - (1.0 + h2)) < 0.03
    np.testing.assert_array_equal(shrunk[YAW], plain[YAW])
