"""USD exporter: the stage reopens, samples and camera read back, validators pass, the camera projects like the source."""

from __future__ import annotations

import numpy as np
import pytest

from exporter_scenes import crossing_scene
from popup.geometry import project_points

usd_exporter = pytest.importorskip("exporters.usd")


@pytest.fixture(scope="module", params=[("usda", False), ("usdc", True), ("usdz", True)],
                ids=["usda-static-camera", "usdc-moving-camera", "usdz-moving-camera"])
def exported(request, tmp_path_factory):
    usd_format, moving = request.param
    scene = crossing_scene(moving_camera=moving)
    out = tmp_path_factory.mktemp("usd")
    main = usd_exporter.export(scene, out, usd_format=usd_format)
    return scene, main


def test_stage_metadata(exported):
    from pxr import Usd, UsdGeom

    scene, main = exported
    stage = Usd.Stage.Open(str(main))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == scene.rate
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, len(scene.times) - 1.0)
    assert stage.GetDefaultPrim().GetPath() == "/World"
    car = stage.GetPrimAtPath("/World/Actors/car_2")
    assert car.GetCustomDataByKey("trackId") == "car-2"
    assert car.GetCustomDataByKey("dimensions") == {"length": 4.0, "width": 1.7, "height": 1.45}
    assert car.GetCustomDataByKey("meanStd")["x"] == pytest.approx(0.2)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Actors/car_2/Body/Mesh"))
    assert len(mesh.GetPointsAttr().Get()) > 8  # the referenced car asset resolved
    # The track starts at step 5: hidden before, shown from then on.
    visibility = UsdGeom.Imageable(car).GetVisibilityAttr()
    assert visibility.Get(4) == UsdGeom.Tokens.invisible and visibility.Get(5) == UsdGeom.Tokens.inherited


def test_car_mesh_fills_the_actor_box(exported):
    """The composed car (reference + scale + orient + translate) spans exactly the actor's box at a time code."""
    from pxr import Usd, UsdGeom

    scene, main = exported
    stage = Usd.Stage.Open(str(main))
    k = 20
    for actor, name in zip(scene.actors, ("car_1", "car_2")):
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/Actors/{name}/Body/Mesh"))
        points = np.array(mesh.GetPointsAttr().Get(), dtype=float)
        to_world = np.array(mesh.ComputeLocalToWorldTransform(Usd.TimeCode(k)))
        world = points @ to_world[:3, :3] + to_world[3, :3]
        x, y, z, yaw = actor.pose[k]
        c, s = np.cos(yaw), np.sin(yaw)
        local = (world - [x, y, z]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        length, width, height = actor.dimensions
        np.testing.assert_allclose(local.min(axis=0), [-length / 2, -width / 2, 0.0], atol=1e-5)
        np.testing.assert_allclose(local.max(axis=0), [length / 2, width / 2, height], atol=1e-5)


def test_validators_report_no_errors(exported):
    from pxr import Usd, UsdValidation

    _, main = exported
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert len(validators) >= 20
    errors = UsdValidation.ValidationContext(validators).Validate(Usd.Stage.Open(str(main)))
    assert [f"{e.GetName()}: {e.GetMessage()}" for e in errors] == []


def test_time_samples_round_trip_within_1_mm(exported):
    scene, main = exported
    back = usd_exporter.read_back(main.parent)
    assert set(back) == {a.id for a in scene.actors}
    for actor in scene.actors:
        got = back[actor.id]
        np.testing.assert_allclose(got.times, scene.times[actor.present], atol=1e-9)
        want = actor.pose[actor.present]
        assert np.abs(got.pose[:, :3] - want[:, :3]).max() < 1e-3
        dyaw = np.angle(np.exp(1j * (got.pose[:, 3] - want[:, 3])))
        assert np.degrees(np.abs(dyaw)).max() < 0.01  # quatf: float precision


def test_camera_read_back(exported):
    scene, main = exported
    track = usd_exporter.camera_read_back(main.parent)
    src = scene.camera.camera
    assert (track.camera.width, track.camera.height) == (src.width, src.height)
    np.testing.assert_allclose([track.camera.f, track.camera.cx, track.camera.cy], [src.f, src.cx, src.cy], atol=1e-3)
    assert np.abs(track.position - scene.camera.position).max() < 1e-6
    assert np.abs(track.rotation - scene.camera.rotation).max() < 1e-9


def test_camera_projects_within_half_a_pixel(exported):
    """USD's own view and projection matrices put world points where the source pinhole does."""
    from pxr import Gf, Usd, UsdGeom

    scene, main = exported
    stage = Usd.Stage.Open(str(main))
    usd_cam = UsdGeom.Camera(stage.GetPrimAtPath("/World/Camera"))
    cam = scene.camera
    width, height = cam.camera.width, cam.camera.height
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(12, 60, 50), rng.uniform(-8, 8, 50), rng.uniform(0, 3, 50)])
    for k in (0, 25, 40):
        frustum = usd_cam.GetCamera(Usd.TimeCode(k)).frustum
        view_projection = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
        ndc = np.array([view_projection.Transform(Gf.Vec3d(*p)) for p in points])
        usd_px = np.column_stack([(ndc[:, 0] + 1) / 2 * width, (1 - ndc[:, 1]) / 2 * height])
        pinhole = project_points((points - cam.position[k]) @ cam.rotation[k], cam.camera.f, cam.camera.cx,
                                 cam.camera.cy)
        assert np.isfinite(pinhole).all()
        assert np.linalg.norm(usd_px - pinhole, axis=1).max() < 0.5
