"""MuJoCo exporter: compile, step, round trip, camera, rendering and contacts, on real MuJoCo runs."""

from __future__ import annotations

import numpy as np
import pytest
from exporter_scenes import assert_poses_match, crossing_scene, kitti_scene

from popup.geometry import project_points

mujoco_exporter = pytest.importorskip("popup_exporters.mujoco")


@pytest.fixture(scope="module", params=["static-camera", "moving-camera", "kitti-0001"])
def exported(request, tmp_path_factory):
    scene = kitti_scene() if request.param == "kitti-0001" else crossing_scene(request.param == "moving-camera")
    out = tmp_path_factory.mktemp("mujoco")
    mujoco_exporter.export(scene, out)
    return scene, out


def world_corners(pose: np.ndarray, dims) -> np.ndarray:
    """The 8 world corners (8, 3) [m] of a box at bottom-centre pose (x, y, z, yaw)."""
    x, y, z, yaw = pose
    sx, sy, sz = np.meshgrid([-0.5, 0.5], [-0.5, 0.5], [0.0, 1.0], indexing="ij")
    local = np.column_stack([sx.ravel() * dims.length, sy.ravel() * dims.width, sz.ravel() * dims.height])
    c, s = np.cos(yaw), np.sin(yaw)
    return local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + [x, y, z]


def pinhole(scene, k: int, points: np.ndarray) -> np.ndarray:
    """Source-camera pixels of world points at scene step k."""
    cam = scene.camera
    in_camera = (points - cam.position[k]) @ cam.rotation[k]
    return project_points(in_camera, cam.camera.f, cam.camera.cx, cam.camera.cy)


def test_model_compiles_and_steps(exported):
    mujoco = mujoco_exporter.import_mujoco()

    scene, out = exported
    model = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    data = mujoco.MjData(model)
    for _ in range(len(scene.times)):
        mujoco.mj_step(model, data)
    assert model.nmocap == 1 + len(scene.actors)
    assert (model.vis.global_.offwidth, model.vis.global_.offheight) == (1242, 375)
    assert model.opt.timestep == pytest.approx(1 / scene.rate)
    assert data.time == pytest.approx((len(scene.times)) / scene.rate)


def test_round_trip_within_1_cm(exported):
    scene, out = exported
    back = mujoco_exporter.read_back(out)
    assert_poses_match(scene, back, 0.01, 0.1)


def test_camera_read_back(exported):
    scene, out = exported
    track = mujoco_exporter.camera_read_back(out)
    src = scene.camera.camera
    assert (track.camera.width, track.camera.height) == (src.width, src.height)
    np.testing.assert_allclose([track.camera.f, track.camera.cx, track.camera.cy], [src.f, src.cx, src.cy], atol=1e-3)
    assert np.abs(track.position - scene.camera.position).max() < 1e-3
    assert np.abs(track.rotation - scene.camera.rotation).max() < 1e-6


def test_rendered_point_within_1_px_of_pinhole(exported):
    """A small sphere added to the exported model renders where the source pinhole puts it."""
    mujoco = mujoco_exporter.import_mujoco()

    scene, out = exported
    k = 20
    # 25 m ahead, 2.5 m above the camera and 3 m right: in view, above every vehicle.
    point = scene.camera.position[k] + scene.camera.rotation[k] @ [3.0, -2.5, 25.0]
    spec = mujoco.MjSpec.from_file(str(out / "scene.xml"))
    spec.worldbody.add_geom(name="probe", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.15, 0, 0], pos=point,
                            contype=0, conaffinity=0)
    model = spec.compile()
    data = mujoco.MjData(model)
    pos, quat, _ = mujoco_exporter.mocap_trajectories(scene)
    data.mocap_pos[:], data.mocap_quat[:] = pos[:, k], quat[:, k]
    mujoco.mj_forward(model, data)
    with mujoco.Renderer(model, height=375, width=1242) as renderer:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera="source")
        seg = renderer.render()
    rows, cols = np.nonzero((seg[..., 0] == model.geom("probe").id) & (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM))
    assert len(rows) > 20
    rendered = np.array([cols.mean(), rows.mean()]) + 0.5  # pixel (i, j) centre is (j + 0.5, i + 0.5)
    assert np.linalg.norm(rendered - pinhole(scene, k, point)) < 1.0


def test_render_frames_box_silhouette_matches_projection(tmp_path):
    """render_frames draws car-1 (red box) with the bounding box of its projected corners, within 1 px."""
    scene = crossing_scene(moving_camera=True)
    mujoco_exporter.export(scene, tmp_path, shape="box")
    k = 10
    image = mujoco_exporter.render_frames(tmp_path, [scene.frames[k]])[int(scene.frames[k])]
    assert image.shape == (375, 1242, 3) and image.dtype == np.uint8
    r, g, b = (image[..., i].astype(int) for i in range(3))
    rows, cols = np.nonzero((r > 60) & (r > 2 * g) & (r > 2 * b))
    a = scene.actors[0]
    px = pinhole(scene, k, world_corners(a.pose[k], a.dimensions))
    assert abs(cols.min() - px[:, 0].min()) < 1.0 and abs(cols.max() + 1 - px[:, 0].max()) < 1.0
    assert abs(rows.min() - px[:, 1].min()) < 1.0 and abs(rows.max() + 1 - px[:, 1].max()) < 1.0


def test_car_mesh_fills_the_actor_box(exported):
    """The car mesh geom's world vertices span exactly the actor's box (bottom centre, heading, size)."""
    mujoco = mujoco_exporter.import_mujoco()

    scene, out = exported
    model = mujoco.MjModel.from_xml_path(str(out / "scene.xml"))
    data = mujoco.MjData(model)
    k = 30
    pos, quat, _ = mujoco_exporter.mocap_trajectories(scene)
    data.mocap_pos[:], data.mocap_quat[:] = pos[:, k], quat[:, k]
    mujoco.mj_forward(model, data)
    for actor in scene.actors:
        geom = model.geom(f"{actor.id}/car")
        mesh = model.mesh_vertadr[geom.dataid[0]], model.mesh_vertnum[geom.dataid[0]]
        vert = model.mesh_vert[mesh[0]:mesh[0] + mesh[1]]
        world = vert @ data.geom_xmat[geom.id].reshape(3, 3).T + data.geom_xpos[geom.id]
        x, y, z, yaw = actor.pose[k]
        c, s = np.cos(yaw), np.sin(yaw)
        local = (world - [x, y, z]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        half = np.array([actor.dimensions.length / 2, actor.dimensions.width / 2])
        np.testing.assert_allclose(local.min(axis=0), [-half[0], -half[1], 0.0], atol=1e-3)
        np.testing.assert_allclose(local.max(axis=0), [half[0], half[1], actor.dimensions.height], atol=1e-3)


def test_replay_first_contact_within_one_step(exported):
    scene, out = exported
    contacts = mujoco_exporter.first_contacts(out)
    assert [c.actors for c in contacts] == [c.actors for c in scene.collisions]
    for got, want in zip(contacts, scene.collisions):
        assert abs(got.time - want.time) <= 1 / scene.rate + 1e-9
        assert np.linalg.norm(got.position - want.position) < 1.0
    want_lines = [f"first contact {a} / {b} at t = {c.time:.2f} s, xy = ({c.position[0]:.2f}, {c.position[1]:.2f}) m"
                  for c in contacts for a, b in [c.actors]] or ["no contacts between actors"]
    assert mujoco_exporter.replay(out) == want_lines


def test_replay_renders_every_frame(tmp_path):
    scene = crossing_scene(n=6)
    mujoco_exporter.export(scene, tmp_path)
    lines = mujoco_exporter.replay(tmp_path, render=True)
    assert sorted(p.name for p in (tmp_path / "render").iterdir()) == [f"{k:06d}.png" for k in range(6)]
    assert lines[-1].startswith("rendered 6 frames")
