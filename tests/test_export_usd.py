"""USD exporter: the stage reopens, samples and the camera read back, validators pass, the camera is the source's."""

from __future__ import annotations

import numpy as np
import pytest
from exporter_scenes import assert_poses_match, crossing_scene, kitti_scene

from popup.geometry import project_points

usd_exporter = pytest.importorskip("popup_exporters.usd")


@pytest.fixture(scope="module", params=[("usda", "static-camera"), ("usdc", "moving-camera"),
                                        ("usdz", "moving-camera"), ("usda", "kitti-0001")],
                ids=lambda p: "-".join(p))
def exported(request, tmp_path_factory):
    usd_format, which = request.param
    scene = kitti_scene() if which == "kitti-0001" else crossing_scene(which == "moving-camera")
    out = tmp_path_factory.mktemp("usd")
    main = usd_exporter.export(scene, out, usd_format=usd_format)
    return scene, main


def actor_prims(stage) -> dict:
    return {p.GetCustomDataByKey("trackId"): p for p in stage.GetPrimAtPath("/World/Actors").GetChildren()}


def test_stage_metadata(exported):
    from pxr import Usd, UsdGeom

    scene, main = exported
    stage = Usd.Stage.Open(str(main))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == scene.rate
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, len(scene.times) - 1.0)
    assert stage.GetDefaultPrim().GetPath() == "/World"
    prims = actor_prims(stage)
    assert set(prims) == {a.id for a in scene.actors}
    for actor in scene.actors:
        prim = prims[actor.id]
        length, width, height = actor.dimensions
        assert prim.GetCustomDataByKey("dimensions") == {"length": length, "width": width, "height": height}
        assert prim.GetCustomDataByKey("kind") == actor.kind
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prim.GetPath().AppendPath("Body/Mesh")))
        assert len(mesh.GetPointsAttr().Get()) > 8  # the referenced car asset resolved
        visibility = UsdGeom.Imageable(prim).GetVisibilityAttr()
        shown = [visibility.Get(k) == UsdGeom.Tokens.inherited for k in range(len(scene.times))]
        assert shown == list(actor.present)


def test_uncertainty_custom_data(tmp_path):
    from pxr import Usd

    stage = Usd.Stage.Open(str(usd_exporter.export(crossing_scene(), tmp_path)))
    car = stage.GetPrimAtPath("/World/Actors/car_2")  # "car-2" made a valid prim name
    assert car.GetCustomDataByKey("trackId") == "car-2"
    assert car.GetCustomDataByKey("meanStd") == pytest.approx({"x": 0.2, "y": 0.1, "yaw": 0.05})
    std = car.GetAttribute("popup:std")
    assert std.GetTimeSamples() == list(range(5, 41))
    assert tuple(std.Get(12)) == pytest.approx((0.2, 0.1, 0.05))


def test_car_mesh_fills_the_actor_box(exported):
    """The composed car (reference + scale + orient + translate) spans exactly the actor's box at a time code."""
    from pxr import Usd, UsdGeom

    scene, main = exported
    stage = Usd.Stage.Open(str(main))
    prims = actor_prims(stage)
    k = 20
    for actor in scene.actors:
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(prims[actor.id].GetPath().AppendPath("Body/Mesh")))
        points = np.array(mesh.GetPointsAttr().Get(), dtype=float)
        to_world = np.array(mesh.ComputeLocalToWorldTransform(Usd.TimeCode(k)))
        world = points @ to_world[:3, :3] + to_world[3, :3]
        x, y, z, yaw = actor.pose[k]
        c, s = np.cos(yaw), np.sin(yaw)
        local = (world - [x, y, z]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        length, width, height = actor.dimensions
        np.testing.assert_allclose(local.min(axis=0), [-length / 2, -width / 2, 0.0], atol=1e-4)  # quatf orient
        np.testing.assert_allclose(local.max(axis=0), [length / 2, width / 2, height], atol=1e-4)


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
    assert_poses_match(scene, back, 1e-3, 0.01)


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
    in_camera = np.column_stack([rng.uniform(-15, 15, 50), rng.uniform(-4, 4, 50), rng.uniform(5, 60, 50)])
    for k in (0, len(scene.times) // 2, len(scene.times) - 1):
        points = cam.position[k] + in_camera @ cam.rotation[k].T
        frustum = usd_cam.GetCamera(Usd.TimeCode(k)).frustum
        view_projection = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
        ndc = np.array([view_projection.Transform(Gf.Vec3d(*p)) for p in points])
        usd_px = np.column_stack([(ndc[:, 0] + 1) / 2 * width, (1 - ndc[:, 1]) / 2 * height])
        pinhole = project_points((points - cam.position[k]) @ cam.rotation[k], cam.camera.f, cam.camera.cx,
                                 cam.camera.cy)
        assert np.isfinite(pinhole).all()
        assert np.linalg.norm(usd_px - pinhole, axis=1).max() < 0.5
