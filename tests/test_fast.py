"""The numba fast path agrees with the numpy reference."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from popup.estimators.fast import line_residuals_numba, robust_frame_loglik_numba  # noqa: E402
from popup.estimators.likelihood import line_residuals, robust_frame_loglik  # noqa: E402
from popup.estimators.pf import PFConfig  # noqa: E402
from popup.estimators.reconstruct import reconstruct  # noqa: E402
from popup.geometry import Camera, Dimensions, camera_from_ground_rotation  # noqa: E402
from popup.study.crowd import CrowdModel, simulate_crowd  # noqa: E402
from popup.tracks import OK, Track, Tracks  # noqa: E402

DIMS = Dimensions(4.2, 1.7, 1.5)
CAM = Camera(721.5377, 609.5593, 172.854, 1242, 375)


def _states(n: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """Boxes around the camera: z in [-6, 45] m, so some are partly or wholly behind it."""
    return (rng.uniform(-12, 12, n), rng.uniform(0.5, 3, n), rng.uniform(-6, 45, n), rng.uniform(-np.pi, np.pi, n))


@pytest.mark.parametrize("present", [(0, 1, 2), (0, 2), (1,), ()])
@pytest.mark.parametrize("hidden_px2", [0.0, 295.0])
@pytest.mark.parametrize("per_particle_f", [False, True])
@pytest.mark.parametrize("attitude", [None, (0.5, -0.1)])
def test_numba_matches_numpy(present, hidden_px2, per_particle_f, attitude):
    rng = np.random.default_rng([len(present), int(hidden_px2), per_particle_f])
    ground = None if attitude is None else camera_from_ground_rotation(*attitude)
    n = 3001  # not a multiple of the kernel's block
    x, y, z, yaw = _states(n, rng)
    f = rng.uniform(350, 1400, n) if per_particle_f else 721.5377
    entries = np.repeat(np.array(present, dtype=np.int64), 4)
    points = rng.uniform([-50, -50], [1300, 420], (len(entries), 2, 2))
    fast = line_residuals_numba(x, y, z, yaw, f, DIMS, CAM.cx, CAM.cy, points, entries, hidden_px2, ground=ground)
    ref = line_residuals(x, y, z, yaw, f, DIMS, CAM.cx, CAM.cy, points, entries, hidden_px2, ground=ground)
    for a, b in zip(fast, ref):
        assert a.shape == b.shape == (n, len(entries))
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9)
    r2_only = line_residuals_numba(x, y, z, yaw, f, DIMS, CAM.cx, CAM.cy, points, entries, hidden_px2, lengths=False,
                                   ground=ground)
    np.testing.assert_array_equal(r2_only[0], fast[0])
    assert r2_only[1] is None
    fused = robust_frame_loglik_numba(x, y, z, yaw, f, DIMS, CAM.cx, CAM.cy, points, entries, hidden_px2, 8.0, 0.15,
                                      60.0, ground)
    plain = robust_frame_loglik(x, y, z, yaw, f, DIMS, CAM.cx, CAM.cy, points, entries, hidden_px2, 8.0, 0.15, 60.0,
                                ground)
    np.testing.assert_allclose(fused, plain, rtol=1e-12, atol=1e-9)


def test_a_level_ground_is_the_camera_upright_box():
    """The identity attitude gives exactly today's numbers (the unrotated branch), and so does pitch = roll = 0."""
    rng = np.random.default_rng(7)
    x, y, z, yaw = _states(500, rng)
    entries = np.array([0, 1, 2, 2])
    points = rng.uniform([-50, -50], [1300, 420], (4, 2, 2))
    plain = line_residuals_numba(x, y, z, yaw, 700.0, DIMS, CAM.cx, CAM.cy, points, entries, 295.0)
    level = line_residuals_numba(x, y, z, yaw, 700.0, DIMS, CAM.cx, CAM.cy, points, entries, 295.0,
                                 ground=camera_from_ground_rotation(0.0, 0.0))
    for a, b in zip(plain, level):
        np.testing.assert_array_equal(a, b)


def test_ties_go_to_the_first_edge():
    """A box wholly behind the camera has all corners at one point: every edge ties."""
    points = np.array([[[10.0, 20.0], [30.0, 40.0]]] * 3)
    entries = np.array([0, 1, 2])
    one = np.ones(2)
    fast = line_residuals_numba(0 * one, one, -5 * one, 0 * one, 700.0, DIMS, 600.0, 180.0, points, entries, 50.0)
    ref = line_residuals(0 * one, one, -5 * one, 0 * one, 700.0, DIMS, 600.0, 180.0, points, entries, 50.0)
    for a, b in zip(fast, ref):
        np.testing.assert_array_equal(a, b)


def _one_car(frames: int) -> Tracks:
    """A car crossing the view at about 15 m, 10 fps."""
    t = np.arange(frames) / 10.0
    states = np.stack([-3.0 + 8.0 * t, np.full(frames, 1.6), 15.0 + 0.5 * t, np.full(frames, 0.05),
                       np.full(frames, CAM.f)], axis=1)
    track = Track("car", DIMS, np.arange(frames, dtype=np.int64), t, states, np.full_like(states, np.nan),
                  (OK,) * frames, np.zeros(frames, dtype=np.int64))
    return Tracks("synthetic", {}, CAM, (track,), format="popup.truth/1")


def test_reconstruct_same_with_either_engine():
    ann = simulate_crowd(_one_car(4), (CAM.width, CAM.height), model=CrowdModel.perfect(), seed=0)
    options = PFConfig(particles=2000, search_particles=2000, ground_particles=1000, fine_particles=1000)
    numpy_run, numba_run = (reconstruct(ann, "pf", engine=e, seed=3, progress=False, options=options)
                            for e in ("numpy", "numba"))
    a, b = numpy_run.tracks.tracks[0], numba_run.tracks.tracks[0]
    assert a.status == b.status
    np.testing.assert_allclose(b.states, a.states, rtol=0, atol=1e-6)
    np.testing.assert_allclose(b.std, a.std, rtol=0, atol=1e-6)
    assert numba_run.tracks.camera.f == pytest.approx(numpy_run.tracks.camera.f, abs=1e-6)
