"""Conventions of popup.geometry against real KITTI labels and first principles."""

import numpy as np
import pytest
from conftest import KITTI

from popup.geometry import (
    EDGE_FACES,
    EDGES,
    Dimensions,
    camera_from_ground_rotation,
    cuboid_corners,
    ground_cuboid_corners,
    ground_from_camera_points,
    ground_visible_faces,
    orientation_error,
    paper_angular_diff,
    project_cuboid,
    visible_faces,
    world_from_camera_rotation,
    wrap_angle,
    yaw_camera_from_world,
    yaw_world_from_camera,
)
from popup.kitti import read_kitti_calib, read_labels


def test_projected_kitti_boxes_match_their_2d_labels():
    labels = read_labels(KITTI / "label_02" / "0000.txt")
    calib = read_kitti_calib(KITTI / "calib" / "0000.txt")
    cam = calib.camera
    rows = labels.select(np.isin(labels.kind, ["Car", "Van"]) & (labels.truncated == 0) & (labels.frame < 40))
    assert len(rows.frame) > 20
    for i in range(len(rows.frame)):
        dims = Dimensions(*rows.dimensions[i])
        state = rows.location[i] + calib.t_cam2
        px = project_cuboid(*state, rows.rotation_y[i], dims, cam.f, cam.cx, cam.cy)
        box = [px[:, 0].min(), px[:, 1].min(), px[:, 0].max(), px[:, 1].max()]
        # KITTI's 2D boxes are the projected 3D boxes clipped to the image: a few px apart at most.
        np.testing.assert_allclose(np.clip(box, [0, 0, 0, 0], [cam.width, cam.height] * 2), rows.bbox[i], atol=4.0)
        # Our pinhole with camera 2's offset equals KITTI's P2 exactly (the baseline term).
        corners0 = cuboid_corners(*rows.location[i], rows.rotation_y[i], dims)
        h = np.c_[corners0, np.ones(8)] @ calib.P2.T
        np.testing.assert_allclose(h[:, :2] / h[:, 2:], px, atol=1e-9)


def test_calibration_offset_is_the_stereo_baseline_of_camera_2():
    calib = read_kitti_calib(KITTI / "calib" / "0000.txt")
    assert calib.t_cam2[0] == pytest.approx(0.06, abs=0.01)  # camera 2 is 6 cm left of camera 0
    assert (calib.camera.width, calib.camera.height) == (1242, 375)


def test_each_entry_has_four_parallel_edges_of_its_dimension():
    rng = np.random.default_rng(0)
    dims = Dimensions(4.2, 1.7, 1.5)
    for _ in range(20):
        c = cuboid_corners(*rng.uniform(-10, 10, 3), rng.uniform(-np.pi, np.pi), dims)
        for e, size in enumerate(dims):
            vec = c[EDGES[e, :, 1]] - c[EDGES[e, :, 0]]
            np.testing.assert_allclose(np.linalg.norm(vec, axis=1), size, atol=1e-12)
            np.testing.assert_allclose(np.abs(vec @ vec[0]) / size**2, 1.0, atol=1e-12)  # parallel
    assert len({tuple(sorted(e)) for e in EDGES.reshape(-1, 2).tolist()}) == 12


def test_height_edges_run_top_to_bottom_and_the_bottom_centre_is_the_location():
    c = cuboid_corners(1.0, 1.6, 20.0, 0.3, Dimensions(4.0, 1.8, 1.5))
    np.testing.assert_allclose(c[:4, 1], 1.6)  # bottom face at y
    np.testing.assert_allclose(c[4:, 1], 0.1)  # top face 1.5 m above (y down)
    np.testing.assert_allclose(c[:4].mean(0), [1.0, 1.6, 20.0])
    assert np.all(c[EDGES[2, :, 0], 1] < c[EDGES[2, :, 1], 1])


def test_visible_faces_from_in_front_and_above():
    dims = Dimensions(4.0, 1.8, 1.5)
    # Box 20 m ahead, heading straight at the camera (yaw = +pi/2: heading (0, 0, -1)), camera above its top.
    vis = visible_faces(np.array(0.0), np.array(1.6), np.array(20.0), np.array(np.pi / 2), dims)
    assert vis.tolist() == [True, False, False, False, False, True]  # front and top
    assert EDGE_FACES.shape == (3, 4, 2)


def test_positive_pitch_looks_down_and_level_axes_are_the_world_convention():
    R = world_from_camera_rotation()
    np.testing.assert_allclose(R @ [0, 0, 1], [1, 0, 0])  # optical axis: world +x
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0])  # image right: world -y
    np.testing.assert_allclose(R @ [0, 1, 0], [0, 0, -1])  # image down: world -z
    assert (world_from_camera_rotation(pitch=0.2) @ [0, 0, 1])[2] == pytest.approx(-np.sin(0.2))


def test_yaw_conversions_round_trip_and_agree_with_the_heading():
    rng = np.random.default_rng(1)
    yaw = rng.uniform(-np.pi, np.pi, 50)
    w = yaw_world_from_camera(yaw)
    np.testing.assert_allclose(wrap_angle(w - (-yaw - np.pi / 2)), 0, atol=1e-12)
    np.testing.assert_allclose(wrap_angle(yaw_camera_from_world(w) - yaw), 0, atol=1e-12)
    assert yaw_world_from_camera(-np.pi / 2) == pytest.approx(0.0)  # heading away from the camera = world +x


def test_orientation_error_is_modulo_pi():
    assert orientation_error(0.1, 0.1 + np.pi) == pytest.approx(0.0, abs=1e-12)
    assert orientation_error(0.0, np.pi / 2) == pytest.approx(np.pi / 2)
    assert orientation_error(3.1, -3.1) == pytest.approx(2 * np.pi - 6.2)
    e = orientation_error(np.linspace(-4, 4, 101), 0.3)
    assert e.min() >= 0 and e.max() <= np.pi / 2
    assert paper_angular_diff(0.0, np.pi / 2 + 0.1) == pytest.approx(np.pi / 2 - 0.1)


def test_ground_attitude_is_a_camera_turned_about_its_centre():
    """A box upright in a level camera's frame, seen by the same camera pitched and rolled: the ground
    corner builder puts it exactly where rotating the level corners does, with the same yaw."""
    dims = Dimensions(4.2, 1.7, 1.5)
    rng = np.random.default_rng(3)
    level = np.stack([rng.uniform(-8, 8, 20), np.full(20, 6.0), rng.uniform(8, 40, 20)], axis=1)
    yaw = rng.uniform(-np.pi, np.pi, 20)
    for pitch, roll in ((np.radians(30), 0.0), (np.radians(15), np.radians(-4)), (-0.1, 0.2)):
        r = camera_from_ground_rotation(pitch, roll)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        seen = level @ r.T  # bottom centres in the pitched camera's frame
        expected = cuboid_corners(*level.T, yaw, dims) @ r.T
        np.testing.assert_allclose(ground_cuboid_corners(*seen.T, yaw, dims, r), expected, atol=1e-12)
        np.testing.assert_allclose(ground_from_camera_points(seen, r), level, atol=1e-12)
        np.testing.assert_array_equal(ground_visible_faces(*seen.T, yaw, dims, r),
                                      visible_faces(*level.T, yaw, dims))
    # Pitch positive looking down: the ground normal (down) leans towards the optical axis; a point
    # straight ahead on the ground of a level camera moves up the image when the camera pitches down.
    r = camera_from_ground_rotation(np.radians(30), 0.0)
    np.testing.assert_allclose(r @ [0, 1, 0], [0, np.cos(np.radians(30)), np.sin(np.radians(30))], atol=1e-12)
    assert (r @ [0.0, 6.0, 20.0])[1] < 6.0
    # The ground's downward normal is the world's down seen from the camera (world_from_camera_rotation).
    for pitch, roll in ((0.3, 0.0), (0.0, 0.1), (0.2, -0.05)):
        np.testing.assert_allclose(camera_from_ground_rotation(pitch, roll) @ [0, 1, 0],
                                   world_from_camera_rotation(pitch, roll).T @ [0, 0, -1], atol=1e-12)
    np.testing.assert_array_equal(camera_from_ground_rotation(0.0, 0.0), np.eye(3))
    np.testing.assert_array_equal(ground_cuboid_corners(*level.T, yaw, dims), cuboid_corners(*level.T, yaw, dims))


def test_a_camera_looking_down_sees_the_roof():
    dims = Dimensions(4.2, 1.7, 1.5)
    ground = np.array([0.0, 6.0, 12.0])  # 6 m below a camera, 12 m ahead
    r = camera_from_ground_rotation(np.radians(30), 0.0)
    x, y, z = r @ ground
    top = ground_visible_faces(np.array(x), np.array(y), np.array(z), np.array(0.3), dims, r)[..., 5]
    assert bool(top)
    # A level camera 1 m over the ground does not see a 1.5 m high roof.
    assert not bool(visible_faces(np.array(0.0), np.array(1.0), np.array(12.0), np.array(0.3), dims)[..., 5])
