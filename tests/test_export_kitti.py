"""KITTI tracking labels: written, read back with Popup's own KITTI reader, projected."""

from __future__ import annotations

import numpy as np
import pytest
from scene_cases import HEIGHT, PITCH, tracks_from_world

from popup.errors import InputError
from popup.geometry import Dimensions, project_cuboid
from popup.kitti import read_kitti_calib, read_labels
from popup.scene_builder import build_scene
from popup_exporters import kitti

KEY_TIMES = np.arange(0.0, 4.01, 0.5)


def test_labels_round_trip_and_calib(tmp_path):
    scene = build_scene(tracks_from_world(KEY_TIMES), camera_height=HEIGHT, pitch=PITCH, roll=0.0)
    main = kitti.export(scene, tmp_path)
    labels = read_labels(main)
    assert set(labels.kind) == {"Car"} and labels.frame.min() == 0 and labels.frame.max() == 40
    calib = read_kitti_calib(tmp_path / "calib" / "0000.txt", image_size=(1242, 375))
    assert calib.camera.f == scene.camera.camera.f and np.allclose(calib.t_cam2, 0)
    back = kitti.read_back(tmp_path)
    for a in scene.actors:
        p = back[a.id]
        k = np.searchsorted(scene.times, p.times - 1e-9)
        assert np.abs(p.pose[:, :3] - a.pose[k, :3]).max() < 0.01
        assert np.degrees(np.abs(p.pose[:, 3] - a.pose[k, 3])).max() < 0.1
    assert kitti.dimensions(tmp_path)["car-b"] == scene.actor("car-b").dimensions
    # bbox: the label's 2D box is its 3D box projected and clipped to the image (labels keep cm and 0.01 px).
    row = labels.select(labels.frame == 30)
    assert len(row.frame) == 2 and np.all(row.bbox[:, 2] > row.bbox[:, 0])
    cam = calib.camera
    for i in range(len(row.frame)):
        px = project_cuboid(*(row.location[i] + calib.t_cam2), row.rotation_y[i], Dimensions(*row.dimensions[i]),
                            cam.f, cam.cx, cam.cy)
        box = np.clip([px[:, 0].min(), px[:, 1].min(), px[:, 0].max(), px[:, 1].max()], 0, [cam.width, cam.height] * 2)
        np.testing.assert_allclose(row.bbox[i], box, atol=1.0)


def test_a_broken_marker_is_one_clear_error(tmp_path):
    scene = build_scene(tracks_from_world(KEY_TIMES), camera_height=HEIGHT, pitch=PITCH, roll=0.0)
    kitti.export(scene, tmp_path)
    (tmp_path / kitti.MARKER).write_text("{")
    with pytest.raises(InputError, match=f"{kitti.MARKER}: not valid JSON"):
        kitti.read_back(tmp_path)
    (tmp_path / kitti.MARKER).unlink()
    with pytest.raises(InputError, match="not a KITTI export folder"):
        kitti.read_back(tmp_path)


def test_labels_follow_a_moving_camera_between_scene_steps(tmp_path):
    """At a scene rate below the video's, each frame's labels are relative to the camera at that frame's time."""
    from popup.scene import CameraTrack, camera_at, source_frames

    scene = build_scene(tracks_from_world(KEY_TIMES), camera_height=HEIGHT, pitch=PITCH, roll=0.0, rate=4.0)
    n = len(scene.times)
    moving = scene.camera.position + np.outer(scene.times, [8.0, 1.0, 0.0])  # the camera drives at 8 m/s
    scene = scene._replace(camera=CameraTrack(scene.camera.camera, moving, scene.camera.rotation))
    assert n > 2 and not np.allclose(scene.frames, np.round(scene.frames))  # frames fall between steps
    labels = read_labels(kitti.export(scene, tmp_path))
    frames, times = source_frames(scene)
    rot, centre = camera_at(scene.camera, scene.times, times)
    k = int(np.flatnonzero(frames == 13)[0])
    want = []
    for a in scene.actors:
        if a.present.all():
            world = np.array([np.interp(times[k], scene.times, a.pose[:, j]) for j in range(3)])
            want.append(rot[k].T @ (world - centre[k]))
    got = labels.select(labels.frame == 13).location
    assert len(got) >= 1 and len(want) == 2  # a box too near or outside the image gets no label
    d = np.linalg.norm(got[:, None, :] - np.array(want)[None, :, :], axis=-1)
    assert np.all(d.min(axis=1) < 0.02), d  # labels keep centimetres
