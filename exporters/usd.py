"""USD export: an animated stage for Omniverse, usdview or a CARLA-side loader.

Files written into ``out``: ``scene.usda`` (or ``scene.usdc`` with
``usd_format="usdc"``) and the car asset ``car.usda``/``car.usdc`` it
references; with ``usd_format="usdz"`` just ``scene.usdz``, a package holding
both.

Conventions converted:

- Stage: ``upAxis = Z``, ``metersPerUnit = 1``, so Popup's world frame is the
  stage frame unchanged (x, y, z in metres, yaw counter-clockwise about +z).
- Time: ``timeCodesPerSecond = framesPerSecond = scene rate``; the sample at
  scene time t has time code ``t * rate`` (step k of a scene starting at t0 is
  ``t0 * rate + k``); start/end time codes cover the scene.
- ``/World`` (default prim, kind assembly) holds ``Ground``, ``Road`` (a
  mesh over the lanes), ``Sun`` (a distant light), ``Actors`` and ``Camera``;
  its ``customData.popup`` records the scene format and provenance.
- Each actor is an Xform ``/World/Actors/<name>`` (name: the track id made a
  valid identifier; the real id is ``customData.trackId``) whose origin is
  Popup's reference point, the bottom centre of the box: a time-sampled
  ``xformOp:translate`` (double3, bottom centre [m]) and ``xformOp:orient``
  (quatf, rotation by yaw about +z), sampled only at the steps where the track
  exists, plus a time-sampled ``visibility`` that hides it elsewhere.  Its
  child ``Body`` references ``car.usd*`` (a unit car mesh filling
  [-0.5, 0.5]^2 x [0, 1], x forward) and scales it by (length, width, height).
  ``customData``: ``trackId``, ``kind``, ``dimensions`` (length, width,
  height [m]), ``meanStd`` (mean 1-sigma x, y [m], yaw [rad]); the per-step
  1-sigma is the time-sampled attribute ``popup:std`` (double3).  A scene with
  joint posterior samples also gives each sampled actor the time-sampled
  ``popup:covXY`` (matrix2d: the world covariance of the bottom centre over the
  samples [m^2]) and ``customData.posteriorSamples`` (how many).
- ``/World/Camera`` reproduces the source pinhole (f, cx, cy [px], W x H) with
  ``horizontalAperture = 20.955``, ``verticalAperture = 20.955 H / W``,
  ``focalLength = f * 20.955 / W``, ``horizontalApertureOffset = (W/2 - cx) *
  20.955 / W`` and ``verticalApertureOffset = (cy - H/2) * 20.955 / W`` (Popup's
  pixel convention: origin at the top-left corner of the top-left pixel).  Its
  transform is the camera pose with USD's camera axes (x right, y up, looking
  down -z), i.e. Popup's camera frame (x right, y down, z forward) turned by
  pi about x; time-sampled when the camera moves.  ``customData`` has
  ``imageWidth``/``imageHeight`` [px].
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from popup.export import Exporter
from popup.geometry import Camera, wrap_angle
from popup.scene import ActorPoses, CameraTrack, Scene

from .car_mesh import actor_colour, unit_car

FORMATS = ("usda", "usdc", "usdz")
APERTURE = 20.955  # horizontal aperture [mm, by USD convention]; only ratios affect the image
_CV_TO_USD = np.diag([1.0, -1.0, -1.0])


def export(scene: Scene, out: Path, *, usd_format: str = "usda", **opts) -> Path:
    """Write the stage (and its car asset) into ``out``; returns the stage file."""
    if usd_format not in FORMATS:
        raise ValueError(f"usd_format must be one of {', '.join(FORMATS)}, not {usd_format!r}")
    out = Path(out)
    if usd_format != "usdz":
        return _write_stage(scene, out, usd_format)
    import tempfile

    from pxr import Sdf, UsdUtils

    with tempfile.TemporaryDirectory() as tmp:
        root = _write_stage(scene, Path(tmp), "usdc")
        if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(root)), str(out / "scene.usdz")):
            raise RuntimeError(f"could not package {root} as usdz")
    return out / "scene.usdz"


def _write_stage(scene: Scene, out: Path, ext: str) -> Path:
    from pxr import Gf, Kind, Usd, UsdGeom, UsdLux

    asset = _write_car_asset(out / f"car.{ext}")
    stage = Usd.Stage.CreateNew(str(out / f"scene.{ext}"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    codes = _time_codes(scene)
    stage.SetTimeCodesPerSecond(scene.rate)
    stage.SetFramesPerSecond(scene.rate)
    stage.SetStartTimeCode(codes[0])
    stage.SetEndTimeCode(codes[-1])
    world = UsdGeom.Xform.Define(stage, "/World").GetPrim()
    stage.SetDefaultPrim(world)
    Usd.ModelAPI(world).SetKind(Kind.Tokens.assembly)
    provenance = {k: str(v) for k, v in scene.source.items()}
    world.SetCustomDataByKey("popup", {"format": "popup.scene/1", "source": provenance})

    _ground_and_road(stage, scene)
    UsdLux.DistantLight.Define(stage, "/World/Sun").AddRotateXYZOp().Set(Gf.Vec3f(30.0, 0.0, 20.0))
    actors = UsdGeom.Scope.Define(stage, "/World/Actors").GetPrim()
    Usd.ModelAPI(actors).SetKind(Kind.Tokens.group)
    for i, actor in enumerate(scene.actors):
        rgb = actor_colour(actor.kind, i)
        _add_actor(stage, actors.GetPath(), actor, codes, asset.name, rgb)
    _add_camera(stage, scene, codes)
    stage.GetRootLayer().Save()
    return out / f"scene.{ext}"


def _time_codes(scene: Scene) -> NDArray[np.float64]:
    return scene.times[0] * scene.rate + np.arange(len(scene.times))


def _write_car_asset(path: Path) -> Path:
    """The unit car as a ``UsdGeom.Mesh`` ``/Car/Mesh`` in a layer of its own (default prim ``/Car``)."""
    from pxr import Kind, Usd, UsdGeom

    mesh = unit_car()
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/Car").GetPrim()
    stage.SetDefaultPrim(root)
    Usd.ModelAPI(root).SetKind(Kind.Tokens.component)
    _define_mesh(stage, "/Car/Mesh", mesh.vertices, mesh.faces, (0.6, 0.6, 0.6))
    stage.GetRootLayer().Save()
    return path


def _define_mesh(stage, path: str, vertices: NDArray, faces: NDArray, rgb):
    from pxr import Usd, UsdGeom, Vt

    geom = UsdGeom.Mesh.Define(stage, path)
    geom.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(vertices, dtype=np.float32)))
    geom.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), faces.shape[1], dtype=np.int32)))
    geom.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(np.asarray(faces, dtype=np.int32).ravel()))
    geom.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    geom.CreateDisplayColorAttr([tuple(float(c) for c in rgb)])
    geom.CreateExtentAttr(UsdGeom.Boundable.ComputeExtentFromPlugins(geom, Usd.TimeCode.Default()))
    return geom


def _ground_and_road(stage, scene: Scene) -> None:
    """A 400 m ground square around the actors and the road as a strip of quads over its lanes."""
    road = scene.road
    d = np.gradient(road.centerline, axis=0)
    left = np.column_stack([-d[:, 1], d[:, 0]]) / np.linalg.norm(d, axis=1, keepdims=True)
    edges = (road.centerline + left * road.lanes_left * road.lane_width,
             road.centerline - left * road.lanes_right * road.lane_width)
    m = len(road.centerline)
    vertices = np.column_stack([np.vstack(edges), np.full(2 * m, 0.01)])
    faces = np.array([[j, j + m, j + m + 1, j + 1] for j in range(m - 1)])
    _define_mesh(stage, "/World/Road", vertices, faces, (0.25, 0.25, 0.27))
    centre = np.nanmean(np.vstack([a.pose[a.present, :2] for a in scene.actors] + [road.centerline]), axis=0)
    corners = centre + 200.0 * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])
    _define_mesh(stage, "/World/Ground", np.column_stack([corners, np.zeros(4)]), np.array([[0, 1, 2, 3]]),
                 (0.42, 0.47, 0.42))


def _add_actor(stage, parent, actor, codes: NDArray, asset: str, rgb) -> None:
    from pxr import Gf, Sdf, Tf, UsdGeom, Vt

    name = Tf.MakeValidIdentifier(actor.id)
    while stage.GetPrimAtPath(parent.AppendChild(name)):
        name += "_"
    xform = UsdGeom.Xform.Define(stage, parent.AppendChild(name))
    prim = xform.GetPrim()
    length, width, height = (float(v) for v in actor.dimensions)
    prim.SetCustomDataByKey("trackId", actor.id)
    prim.SetCustomDataByKey("kind", actor.kind)
    prim.SetCustomDataByKey("dimensions", {"length": length, "width": width, "height": height})
    mean_std = np.nanmean(actor.std, axis=0) if np.isfinite(actor.std).any() else np.full(3, np.nan)
    prim.SetCustomDataByKey("meanStd", {"x": float(mean_std[0]), "y": float(mean_std[1]), "yaw": float(mean_std[2])})
    translate = xform.AddTranslateOp(precision=UsdGeom.XformOp.PrecisionDouble)
    orient = xform.AddOrientOp()
    std = prim.CreateAttribute("popup:std", Sdf.ValueTypeNames.Double3)
    cov = actor.cov_xy()
    cov_attr = None
    if cov is not None:
        cov_attr = prim.CreateAttribute("popup:covXY", Sdf.ValueTypeNames.Matrix2d)
        prim.SetCustomDataByKey("posteriorSamples", int(len(actor.samples)))
    visibility = xform.CreateVisibilityAttr()
    for k in np.flatnonzero(actor.present):
        x, y, z, yaw = (float(v) for v in actor.pose[k])
        translate.Set(Gf.Vec3d(x, y, z), codes[k])
        orient.Set(Gf.Quatf(np.cos(yaw / 2), Gf.Vec3f(0.0, 0.0, np.sin(yaw / 2))), codes[k])
        std.Set(Gf.Vec3d(*(float(v) for v in actor.std[k])), codes[k])
        if cov_attr is not None and cov is not None:
            cov_attr.Set(Gf.Matrix2d(*(float(v) for v in cov[k].ravel())), codes[k])
    changes = np.flatnonzero(np.diff(actor.present.astype(int), prepend=-1))
    for k in changes:
        visibility.Set(UsdGeom.Tokens.inherited if actor.present[k] else UsdGeom.Tokens.invisible, codes[k])
    body = UsdGeom.Xform.Define(stage, prim.GetPath().AppendChild("Body"))
    body.GetPrim().GetReferences().AddReference(f"./{asset}")
    body.AddScaleOp().Set(Gf.Vec3f(length, width, height))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(body.GetPath().AppendChild("Mesh")))
    mesh.GetDisplayColorAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*rgb)]))


def _camera_matrix(position: NDArray, rotation: NDArray):
    """USD row-vector local-to-world matrix of a camera at ``position`` with world_from_camera ``rotation``."""
    from pxr import Gf

    m = np.eye(4)
    m[:3, :3] = (rotation @ _CV_TO_USD).T
    m[3, :3] = position
    return Gf.Matrix4d(m.tolist())


def _add_camera(stage, scene: Scene, codes: NDArray) -> None:
    from pxr import Gf, UsdGeom

    track = scene.camera
    cam = track.camera
    usd_cam = UsdGeom.Camera.Define(stage, "/World/Camera")
    scale = APERTURE / cam.width
    usd_cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    usd_cam.CreateHorizontalApertureAttr(APERTURE)
    usd_cam.CreateVerticalApertureAttr(cam.height * scale)
    usd_cam.CreateFocalLengthAttr(cam.f * scale)
    usd_cam.CreateHorizontalApertureOffsetAttr((cam.width / 2 - cam.cx) * scale)
    usd_cam.CreateVerticalApertureOffsetAttr((cam.cy - cam.height / 2) * scale)
    usd_cam.CreateClippingRangeAttr(Gf.Vec2f(0.1, 10000.0))
    usd_cam.GetPrim().SetCustomDataByKey("imageWidth", int(cam.width))
    usd_cam.GetPrim().SetCustomDataByKey("imageHeight", int(cam.height))
    op = usd_cam.AddTransformOp()
    moving = np.ptp(track.position, axis=0).max() > 0 or np.ptp(track.rotation, axis=0).max() > 0
    if moving:
        for k, code in enumerate(codes):
            op.Set(_camera_matrix(track.position[k], track.rotation[k]), code)
    else:
        op.Set(_camera_matrix(track.position[0], track.rotation[0]))


def _open(out: Path):
    from pxr import Usd

    files = sorted(Path(out).glob("scene.usd[acz]"))
    if len(files) != 1:
        raise ValueError(f"{out}: expected one scene.usda, scene.usdc or scene.usdz, found {len(files)}")
    stage = Usd.Stage.Open(str(files[0]))
    if stage is None:
        raise ValueError(f"{files[0]}: USD cannot open it")
    return stage


def read_back(out: Path) -> dict[str, ActorPoses]:
    """Reopen the stage; per ``customData.trackId``, the translate/orient samples in Popup's world frame."""
    from pxr import Usd, UsdGeom

    stage = _open(out)
    rate = stage.GetTimeCodesPerSecond()
    poses = {}
    for prim in stage.GetPrimAtPath("/World/Actors").GetChildren():
        ops = {op.GetOpType(): op for op in UsdGeom.Xformable(prim).GetOrderedXformOps()}
        translate, orient = ops[UsdGeom.XformOp.TypeTranslate], ops[UsdGeom.XformOp.TypeOrient]
        codes = np.array(translate.GetTimeSamples())
        xyz = np.array([translate.Get(Usd.TimeCode(c)) for c in codes])
        quat = [orient.Get(Usd.TimeCode(c)) for c in codes]
        # Rotation about +z only: yaw = 2 atan2(qz, qw).
        yaw = np.array([2.0 * np.arctan2(q.GetImaginary()[2], q.GetReal()) for q in quat])
        poses[prim.GetCustomDataByKey("trackId")] = ActorPoses(codes / rate, np.column_stack([xyz, wrap_angle(yaw)]))
    return poses


def camera_read_back(out: Path) -> CameraTrack:
    """The exported camera: the pinhole from its apertures, the pose at every time code of the stage."""
    from pxr import Usd, UsdGeom

    stage = _open(out)
    prim = stage.GetPrimAtPath("/World/Camera")
    usd_cam = UsdGeom.Camera(prim)
    width, height = prim.GetCustomDataByKey("imageWidth"), prim.GetCustomDataByKey("imageHeight")
    px = width / usd_cam.GetHorizontalApertureAttr().Get()
    camera = Camera(usd_cam.GetFocalLengthAttr().Get() * px,
                    width / 2 - usd_cam.GetHorizontalApertureOffsetAttr().Get() * px,
                    height / 2 + usd_cam.GetVerticalApertureOffsetAttr().Get() * px, width, height)
    codes = np.arange(stage.GetStartTimeCode(), stage.GetEndTimeCode() + 0.5)
    matrices = np.array([np.array(usd_cam.ComputeLocalToWorldTransform(Usd.TimeCode(c))) for c in codes])
    rotation = np.transpose(matrices[:, :3, :3], (0, 2, 1)) @ _CV_TO_USD
    return CameraTrack(camera, matrices[:, 3, :3], rotation)


EXPORTER = Exporter("usd", "usd", ("pxr", "trimesh", "shapely"), export, read_back,
                    camera_read_back=camera_read_back, options=("usd_format",))
