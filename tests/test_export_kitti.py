"""KITTI tracking labels: written, read back with Popup's own KITTI reader, projected."""

from __future__ import annotations

import numpy as np
import pytest
from scene_cases import HEIGHT, PITCH, tracks_from_world

from exporters import kitti
from popup.errors import InputError
from popup.geometry import Dimensions, project_cuboid, read_kitti_calib
from popup.kitti import read_labels
from popup.scene_builder import build_scene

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
