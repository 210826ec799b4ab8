"""The scene builder: camera-frame tracks to a world-frame :class:`~popup.scene.Scene`.

:func:`build_scene` is the entry point.  It

1. sets the scene clock (``rate`` [Hz] over the span of the usable states);
2. places the camera in the world frame of :mod:`popup.geometry` (origin on
   the ground under the camera at the first frame, +x its forward direction
   on the ground, z up), :mod:`popup.scene_builder.placement`:

   - *static camera* (a traffic camera): at ``camera_height`` [m] above the
     ground (or the height the tracks estimated, when the annotations said the
     camera is static) with the given ``pitch`` / ``roll`` [rad], else the
     tracks' estimated ground (:class:`~popup.tracks.CameraGround`), else
     (tracks without one) the attitude that puts the bottom faces of all
     tracked boxes on one ground plane (least squares, with a weak pull
     towards a level camera so that a degenerate layout stays level);
   - *moving camera*: from per-frame ego poses, a KITTI ``oxts`` file (chained
     through the sequence's ``calib`` file to camera 2) or a pose CSV
     (:mod:`popup.poses`); the ego vehicle then becomes an actor;

3. turns each track into an :class:`~popup.scene.Actor`
   (:mod:`popup.scene_builder.actors`): the annotated states are moved to
   the world, the front/back ambiguity of dimension lines is resolved from
   the direction of travel, and position and unwrapped yaw are resampled to
   the scene rate with monotone cubic (PCHIP) interpolation, which is
   continuous in velocity and never overshoots between frames; speed (along
   the heading) and yaw rate are its derivatives, and the world-frame
   uncertainty is interpolated linearly between annotated frames;

4. lays a road (:mod:`popup.scene_builder.roads`: a straight, flat road whose
   lanes cover every actor's path, or the user's SUMO network / OpenDRIVE
   file) and runs the scene's own collision analysis
   (:func:`popup.scene_builder.collisions.scene_collisions`);

5. where the tracks carry the filter's posterior (``pf``), draws joint
   posterior samples of every track (:func:`popup.estimators.posterior.joint_samples`)
   and moves each to the world exactly as the mean (a static camera's attitude
   the sample's own, drawn from the tracks' estimated ground, or for tracks without one fitted
   afresh to each sample's boxes, so sample ``k`` of every actor shares one
   camera); the collisions are then the pairs' contacts over at least
   :data:`COLLISION_SAMPLES` samples, with probabilities
   (:func:`popup.scene_builder.collisions.sampled_collisions`), and the first
   ``samples`` are kept in the scene.  :func:`variant` is the scene of one sample.
"""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..geometry import Camera, homogeneous, world_from_camera_rotation
from ..poses import EgoPoses, interpolate_poses, write_pose_csv
from ..scene import Actor, CameraTrack, Road, SampleCameras, Scene, save_scene
from ..tracks import ESTIMATED, Track, Tracks, load_tracks
from .actors import ego_actor, track_actor
from .collisions import apart_at_start, sampled_collisions, scene_collisions
from .placement import (
    KITTI_CAMERA_HEIGHT,
    auto_ego_poses,
    checked_camera_height,
    estimate_attitude,
    level_frame,
    ok_states,
    read_ego_poses,
)
from .roads import generated_road, road_from_file, surface_height

DRIFT_SPEED = 2.0
"""A static camera's vehicles all moving together faster than this [m/s] suggest the camera moved."""
DRIFT_SPREAD = 0.25
"""... when their velocities differ from their mean by less than this fraction of it."""
MAX_STEPS = 1_000_000
"""Most scene times a scene may have (about 28 h at 10 Hz; each actor costs ~100 bytes per step)."""
COLLISION_SAMPLES = 200
"""Fewest joint samples the collision probabilities are counted over (a probability's Monte Carlo
std is then at most 0.035)."""
MAX_SAMPLES = 10_000
"""Most joint samples a scene may keep."""
MAX_DRAWS = 20
"""Most joint samples drawn per sample kept (the rest rejected: boxes in contact from the start)."""


class Clock(NamedTuple):
    """Scene times [s] and the matching fractional source frames; the tracks' (time, frame) keys."""

    times: NDArray[np.float64]
    frames: NDArray[np.float64]
    key_times: NDArray[np.float64]
    key_frames: NDArray[np.float64]


class Placement(NamedTuple):
    """The camera in the world: its pose at every scene time, a pose lookup for track times, the ego."""

    world_from_camera: NDArray[np.float64]  # (n, 4, 4) at the scene times
    at_times: Any  # (t (m,)) -> (m, 4, 4)
    ego: Actor | None
    info: dict[str, Any]


def scene_clock(tracks: Tracks, usable: list[tuple[Track, NDArray, NDArray, NDArray]], rate: float) -> Clock:
    """Scene times at ``rate`` [Hz] over the usable states' span, and the source frame at each."""
    t_all = np.concatenate([k[1] for k in usable])
    t0, t1 = float(t_all.min()), float(t_all.max())
    span = (t1 - t0) * rate
    if span >= MAX_STEPS:
        raise InputError(None, "--rate", f"{t1 - t0:g} s of tracks at {rate:g} Hz would be {span:.3g} scene steps "
                                         f"(at most {MAX_STEPS}); lower --rate or check the tracks' times")
    steps = int(math.floor(span + 1e-6)) + 1
    times = t0 + np.arange(steps) / rate
    frame_of: dict[float, float] = {}
    for tr in tracks.tracks:
        for t, f in zip(tr.times, tr.frames):
            frame_of.setdefault(float(t), float(f))
    ft = np.array(sorted(frame_of))
    ff = np.array([frame_of[t] for t in ft])
    frames = np.interp(times, ft, ff) if len(ft) > 1 else np.full(steps, ff[0])
    return Clock(times, frames, ft, ff)


def static_placement(tracks: Tracks, clock: Clock, camera_height: float, pitch: float | None,
                     roll: float | None) -> Placement:
    """A fixed camera ``camera_height`` [m] above the ground; pitch/roll [rad] given, else the tracks'
    estimated ground, else fitted to the boxes."""
    ground = "given"
    if (pitch is None or roll is None) and tracks.ground is not None:
        ground = f"tracks ({tracks.ground.attitude})"
        pitch = tracks.ground.pitch if pitch is None else pitch
        roll = tracks.ground.roll if roll is None else roll
    elif pitch is None or roll is None:
        est_pitch, est_roll = estimate_attitude(tracks, camera_height)
        ground = "estimated"
        pitch = est_pitch if pitch is None else pitch
        roll = est_roll if roll is None else roll
    pose = homogeneous(world_from_camera_rotation(pitch, roll), np.array([0.0, 0.0, camera_height]))
    info = {"camera": "static", "camera_height": camera_height, "pitch": pitch, "roll": roll, "attitude": ground}
    return Placement(np.repeat(pose[None], len(clock.times), axis=0),
                     lambda t_key: np.repeat(pose[None], len(t_key), axis=0), None, info)


def moving_placement(poses: EgoPoses, clock: Clock, camera_height: float | None) -> Placement:
    """A camera moving with the ego vehicle, from its per-frame poses, levelled at the first scene time."""
    height = KITTI_CAMERA_HEIGHT if camera_height is None else camera_height
    interpolate_poses(poses, np.concatenate([clock.frames, clock.key_frames]))  # raises when poses fall short
    level = level_frame(interpolate_poses(poses, clock.frames[:1])[0], height)
    at_scene = level @ interpolate_poses(poses, clock.frames)

    def at_times(t_key: NDArray) -> NDArray:
        return level @ interpolate_poses(poses, np.interp(t_key, clock.key_times, clock.key_frames))

    info: dict[str, Any] = {"camera": "moving", "ego_poses": str(poses.path), "camera_height": height,
                            "camera_height_from": "given"}
    if camera_height is None:
        info.update(camera_height_from="assumed", warnings=[
            f"the camera's height over the road is not known: {KITTI_CAMERA_HEIGHT} m is assumed (KITTI's roof "
            "rig) for the ego vehicle and, with --ego-poses auto, for the metric scale of its motion "
            "(--camera-height or the annotations' camera.height sets it)"])
    return Placement(at_scene, at_times, ego_actor(at_scene, clock.times, height), info)


CAMERA_FRAME_TRACKS = (
    "these tracks were filtered in the camera frame, each car's depth on its own: give the camera's poses to "
    "popup reconstruct --ego-poses too (a file, or auto) and it filters every car in the world, moving or "
    "parked (on kitti-0001 its parked pair's contact probability drops from 0.6 to 0.04)")
"""``popup scene``'s warning when it places camera-frame ``pf`` tracks with a moving camera's poses."""


def common_drift(actors: list[Actor], rate: float) -> str | None:
    """A one-line warning when every vehicle of a static camera's scene moves the same way at the same
    speed, faster than :data:`DRIFT_SPEED` (what a camera that moved itself would show); else None."""
    cars = [a for a in actors if a.kind == "car" and a.present.sum() > 1]
    if len(cars) < 2:
        return None
    velocity = np.array([(a.pose[a.present][-1, :2] - a.pose[a.present][0, :2]) * rate / (a.present.sum() - 1)
                         for a in cars])  # [m/s], start to end of each car's presence
    mean = velocity.mean(axis=0)
    speed = float(np.linalg.norm(mean))
    if speed <= DRIFT_SPEED or np.any(np.linalg.norm(velocity - mean, axis=1) >= DRIFT_SPREAD * speed):
        return None
    return (f"all {len(cars)} vehicles drift together at {speed:.1f} m/s as a static camera sees them: "
            "if the camera moved, give --ego-poses")


def on_the_road(actor: Actor, road: Road) -> Actor:
    """``actor`` standing on the road surface: its bottom face at the road's height where the road's height
    is known (a generated road), its estimated height elsewhere (a user's road file)."""
    ground = surface_height(road, actor.pose[:, :2])
    z = np.where(actor.present & np.isfinite(ground), ground, actor.pose[:, 2])
    return actor._replace(pose=np.column_stack([actor.pose[:, :2], z, actor.pose[:, 3]]))


def _static_height(tracks: Tracks, rate: float, camera_height: float | None, ego_poses: object) -> float | None:
    """The static camera's height [m]: ``camera_height``, else the tracks' estimate when the annotations
    said the camera is static; refuses a moving camera without poses (never silently static)."""
    if not math.isfinite(rate) or rate <= 0:
        raise InputError(None, "--rate", f"expected a positive rate [Hz], found {rate}")
    checked_camera_height(camera_height)
    if ego_poses is not None or camera_height is not None:
        return camera_height
    g = tracks.ground
    if g is not None and g.moving is False and math.isfinite(g.height) and g.height > 0:
        return g.height
    hint = ""
    if g is not None and math.isfinite(g.height):
        hint = (f"; the tracks estimate {g.height:.2f} +- {g.height_std:.2f} m (--camera-height {g.height:.2f}, "
                "or camera.moving false in the annotations, takes it)")
    raise InputError(None, "--camera-height", "a static camera needs its height above the ground "
                                              f"(a moving one needs --ego-poses){hint}")


def build_scene(tracks: Tracks, *, camera_height: float | None = None, pitch: float | None = None,
                roll: float | None = None, ego_poses: EgoPoses | Path | None = None, rate: float = 10.0,
                road: Road | Path | None = None, source: dict[str, Any] | None = None,
                tracks_path: Path | None = None, samples: int = 0, seed: int = 0) -> Scene:
    """A world-frame scene from camera-frame tracks.

    Parameters
    ----------
    camera_height : float, optional
        Camera height above the ground [m]; required for a static camera,
        for a moving one it defaults to :data:`KITTI_CAMERA_HEIGHT`.
    pitch, roll : float, optional
        Static camera attitude [rad] (pitch positive looking down, as in
        :func:`popup.geometry.world_from_camera_rotation`); estimated from the
        tracks' bottom faces when not given.
    ego_poses : EgoPoses or path, optional
        Per-frame camera poses (a moving camera); see :func:`read_ego_poses`.
    rate : float
        Scene rate [Hz].
    road : Road or path, optional
        A SUMO ``.net.xml`` or OpenDRIVE ``.xodr``; default a generated road.
    samples : int
        Joint posterior samples to keep in the scene (the tracks must carry the ``pf`` posterior);
        the collisions are counted over at least :data:`COLLISION_SAMPLES` whenever they do.
    seed : int
        Seed of the samples.
    """
    height_from_tracks = ego_poses is None and camera_height is None
    camera_height = _static_height(tracks, rate, camera_height, ego_poses)
    if isinstance(samples, bool) or not isinstance(samples, int) or not 0 <= samples <= MAX_SAMPLES:
        raise InputError(None, "--samples", f"expected a whole number of samples from 0 to {MAX_SAMPLES}, "
                                            f"found {samples!r}")
    usable = [k for k in ((tr, *ok_states(tr)) for tr in tracks.tracks) if len(k[1])]
    if not usable:
        raise InputError(tracks_path, "tracks", "no usable states: every state is underdetermined")
    clock = scene_clock(tracks, usable, rate)
    f_est = tracks.camera.f
    if not math.isfinite(f_est):
        f_est = float(np.nanmedian(np.concatenate([k[2][:, 4] for k in usable])))
    intrinsics = Camera(float(f_est), tracks.camera.cx, tracks.camera.cy, tracks.camera.width, tracks.camera.height)

    if ego_poses is None:
        assert camera_height is not None  # _static_height
        place = static_placement(tracks, clock, camera_height, pitch, roll)
        if height_from_tracks and tracks.ground is not None:
            place.info.update(camera_height_from="tracks", camera_height_std=tracks.ground.height_std)
    else:
        poses = ego_poses if isinstance(ego_poses, EgoPoses) else read_ego_poses(Path(ego_poses))
        place = moving_placement(poses, clock, camera_height)

    ground = None if tracks.ground is None else tracks.ground.camera_from_ground
    cars = [a for a in (track_actor(tr, place.at_times(t_key), np.arange(len(t_key)), clock.times, ground)
                        for tr, t_key, _, _ in usable) if a is not None]
    actors: list[Actor] = cars + ([place.ego] if place.ego is not None else [])

    if road is None:
        the_road = generated_road(actors)
    elif isinstance(road, Road):
        the_road = road
    else:
        the_road = road_from_file(Path(road))
    actors = [on_the_road(a, the_road) for a in actors]

    src = {"tracks": None if tracks_path is None else str(tracks_path), "method": tracks.method,
           "params": tracks.params, "fps": _fps(clock.key_times, clock.key_frames), **place.info, **(source or {})}
    drift = common_drift(actors, rate) if place.ego is None else None
    if drift is not None:
        src["warnings"] = [*src.get("warnings", []), drift]
    if ego_poses is not None and tracks.method == "pf" and (
            tracks.posterior is None or tracks.posterior.camera_motion is None):
        src["warnings"] = [*src.get("warnings", []), CAMERA_FRAME_TRACKS]
    cam = place.world_from_camera
    collisions = scene_collisions(actors, clock.times)
    cameras = None
    if samples and tracks.posterior is None:
        raise InputError(tracks_path, "posterior", f"--samples {samples}: these tracks carry no posterior (method "
                                                   f"{tracks.method!r}; popup reconstruct --method pf keeps it)")
    if tracks.posterior is not None:
        draws, cameras, info = _sampled_poses(tracks, usable, clock, place, the_road,
                                              max(samples, COLLISION_SAMPLES), seed,
                                              (camera_height, pitch, roll) if ego_poses is None else None)
        src["samples"] = info
        if info["kept"] < samples:
            src.setdefault("warnings", []).append(
                f"kept {info['kept']} of the {samples} samples asked for: the rest of {info['drawn']} drawn had "
                "vehicles in contact from the start")
        with_all = [a._replace(samples=draws[a.id]) if a.id in draws else a for a in actors]
        collisions = sampled_collisions(with_all, clock.times)
        actors = [a._replace(samples=draws[a.id][:samples]) if a.id in draws and samples else a for a in actors]
        cameras = SampleCameras(cameras.seed, cameras.f[:samples],
                                *(None if v is None else v[:samples] for v in (cameras.pitch, cameras.roll))) \
            if samples else None
    return Scene(float(rate), clock.times, clock.frames, CameraTrack(intrinsics, cam[:, :3, 3], cam[:, :3, :3]),
                 tuple(actors), the_road, collisions, src, cameras)


def _sampled_poses(tracks: Tracks, usable: list[tuple[Track, NDArray, NDArray, NDArray]], clock: Clock,
                   place: Placement, road: Road, n: int, seed: int,
                   static: tuple[float | None, float | None, float | None] | None,
                   ) -> tuple[dict[str, NDArray[np.float64]], SampleCameras, dict[str, Any]]:
    """World poses ``(m, times, 4)`` of ``m <= n`` joint samples of every sampled track, each moved to the
    world as the mean is (a static camera's unknown attitude the sample's own, which
    :func:`~popup.estimators.posterior.joint_samples` drew from the tracks' estimated ground, or fitted to the
    sample's own boxes for tracks without one), and what the drawing did.

    Vehicles are solid: a sample in which two boxes overlap at the first time both are present (a contact
    that began before the clip) is impossible under the prior and is rejected, so the samples are the
    posterior conditioned on it; at most :data:`MAX_DRAWS` times ``n`` are drawn.
    """
    from ..estimators.posterior import joint_samples  # the estimators are not needed for scenes without samples

    sampled = [tr.target for tr, *_ in usable if tr.posterior is not None]
    out: dict[str, list[NDArray]] = {t: [] for t in sampled}
    unknown = static is not None and (static[1] is None or static[2] is None)
    refit = unknown and tracks.ground is None
    # The tracks' estimated attitude: each sample's static camera drawn from it (std NaN or 0: kept).
    drawn_attitude = unknown and tracks.ground is not None and tracks.ground.attitude == ESTIMATED
    ground = None if tracks.ground is None else tracks.ground.camera_from_ground
    pitch: list[float] = []
    roll: list[float] = []
    f: list[float] = []
    drawn, batch, first_batch = 0, 0, None
    while len(f) < n and drawn < MAX_DRAWS * n:
        js = joint_samples(tracks, n, seed, batch)
        batch += 1
        for k in range(n):
            tk = tracks._replace(tracks=tuple(tr._replace(states=js.states[tr.target][k]) if tr.target in js.states
                                              else tr for tr in tracks.tracks))
            pk = place
            if refit and static is not None:
                assert static[0] is not None
                pk = static_placement(tk, clock, static[0], static[1], static[2])
            elif drawn_attitude and static is not None and js.pitch is not None and js.roll is not None:
                assert static[0] is not None
                pk = static_placement(tk, clock, static[0],
                                      float(js.pitch[k]) if static[1] is None else static[1],
                                      float(js.roll[k]) if static[2] is None else static[2])
            by_id = tk.by_target()
            actors = {}
            for tr, t_key, _, _ in usable:
                a = track_actor(by_id[tr.target], pk.at_times(t_key), np.arange(len(t_key)), clock.times, ground)
                if a is not None:
                    actors[tr.target] = on_the_road(a, road)
            drawn += 1
            if first_batch is None:
                first_batch = (actors, pk.info, float(js.f[k]))
            if not apart_at_start(list(actors.values()) + ([place.ego] if place.ego is not None else [])):
                continue
            for t in sampled:
                out[t].append(actors[t].pose)
            pitch.append(pk.info["pitch"] if refit or drawn_attitude else np.nan)
            roll.append(pk.info["roll"] if refit or drawn_attitude else np.nan)
            f.append(float(js.f[k]))
            if len(f) == n:
                break
    info = {"drawn": drawn, "kept": len(f), "condition": "every pair apart at its first common time"}
    if not f:
        raise InputError(None, "--samples", f"none of {drawn} joint samples has every pair of vehicles apart at "
                                            "the first time both are seen: the tracks start in contact")
    poses = {t: np.stack(v) for t, v in out.items()}
    per_sample = refit or drawn_attitude
    return poses, SampleCameras(seed, np.array(f), np.array(pitch) if per_sample else None,
                                np.array(roll) if per_sample else None), info


def variant(scene: Scene, k: int) -> Scene:
    """The scene of joint sample ``k``: every sampled actor on its sample's trajectory (speed along the
    heading and yaw rate by central differences at the scene rate), a static camera at the sample's
    attitude, no samples, its own collisions."""
    if scene.samples is None or not 0 <= k < scene.samples.size:
        raise ValueError(f"the scene has no sample {k}")
    actors = []
    for a in scene.actors:
        if a.samples is None:
            actors.append(a._replace(samples=None))
            continue
        pose = a.samples[k]
        speed, yaw_rate = np.full(len(pose), np.nan), np.full(len(pose), np.nan)
        idx = np.flatnonzero(a.present)
        if len(idx) > 1:
            t = scene.times[idx]
            v = np.gradient(pose[idx, :2], t, axis=0)
            speed[idx] = v[:, 0] * np.cos(pose[idx, 3]) + v[:, 1] * np.sin(pose[idx, 3])
            yaw_rate[idx] = np.gradient(pose[idx, 3], t)
        elif len(idx):
            speed[idx], yaw_rate[idx] = 0.0, 0.0
        actors.append(a._replace(pose=pose, speed=speed, yaw_rate=yaw_rate, samples=None))
    camera = scene.camera
    sc = scene.samples
    if sc.pitch is not None and sc.roll is not None and np.isfinite(sc.pitch[k]) and np.isfinite(sc.roll[k]):
        # The static camera of this sample's hypothesis (its attitude fitted to the sample's boxes).
        rot = world_from_camera_rotation(float(sc.pitch[k]), float(sc.roll[k]))
        camera = camera._replace(rotation=np.repeat(rot[None], len(scene.times), axis=0))
    # Not the tracks' mean: a variant is checked against its own scene only (popup verify).
    src = {**scene.source, "tracks": None, "variant_of": scene.source.get("tracks"), "variant": k,
           "samples_seed": scene.samples.seed}
    return scene._replace(actors=tuple(actors), collisions=scene_collisions(actors, scene.times), source=src,
                          samples=None, camera=camera)


def _fps(times: NDArray, frames: NDArray) -> float | None:
    if len(times) < 2 or times[-1] <= times[0]:
        return None
    return round(float((frames[-1] - frames[0]) / (times[-1] - times[0])), 6)


def build_scene_cli(tracks_path: Path, out: Path, *, camera_height: float | None = None,
                    ego_poses: Path | str | None = None, pitch_deg: float | None = None, roll_deg: float | None = None,
                    rate: float = 10.0, road: Path | None = None, calib: Path | None = None,
                    progress: bool = True, samples: int = 0, seed: int = 0) -> Path:
    """``popup scene``: read tracks, build the scene, write ``out`` atomically; angles in degrees.

    ``ego_poses="auto"`` estimates the camera's motion from the video (:func:`auto_ego_poses`) and writes
    the poses beside the scene as ``<scene>-ego.csv``.  Given neither poses nor a camera height, the
    poses ``popup reconstruct --ego-poses`` kept beside the tracks (``params.ego_poses``) are used."""
    tracks = load_tracks(tracks_path)
    for name, value in (("--pitch", pitch_deg), ("--roll", roll_deg)):
        if value is not None and (not math.isfinite(value) or abs(value) >= 90):
            raise InputError(None, name, f"expected an angle in (-90, 90) degrees, found {value}")
    out = Path(out)
    if str(ego_poses) == "auto":
        poses: EgoPoses | None
        poses, camera_height = auto_ego_poses(tracks, Path(tracks_path), camera_height, progress)
        assert poses is not None
        poses = poses._replace(path=write_pose_csv(poses, out.parent / f"{out.stem}-ego.csv"))
    elif ego_poses is None and camera_height is None and isinstance(tracks.params.get("ego_poses"), str):
        # popup reconstruct --ego-poses kept the poses the filter used beside the tracks.
        kept = Path(tracks_path).parent / tracks.params["ego_poses"]
        if not kept.is_file():
            raise InputError(tracks_path, "params.ego_poses", f"the tracks were filtered with the poses in "
                             f"{kept.name}, which is not beside them (give --ego-poses, or --camera-height)")
        poses = read_ego_poses(kept)
    else:
        poses = read_ego_poses(Path(ego_poses), calib) if ego_poses is not None else None
    if road is not None:
        road_from_file(Path(road))  # a bad road file is refused before anything is written
    scene = build_scene(tracks, camera_height=camera_height,
                        pitch=None if pitch_deg is None else math.radians(pitch_deg),
                        roll=None if roll_deg is None else math.radians(roll_deg),
                        ego_poses=poses, rate=rate, road=road, samples=samples, seed=seed,
                        # Recorded relative to the scene file, so the pair can move together.
                        tracks_path=Path(os.path.relpath(Path(tracks_path).resolve(), Path(out).resolve().parent)))
    if road is not None:
        # The road goes beside the scene, which reads it only from there (see popup.scene).
        copy = out.parent / f"{out.stem}-road{''.join(Path(road).suffixes[-2:])}"
        out.parent.mkdir(parents=True, exist_ok=True)
        if Path(road).resolve() != copy.resolve():
            shutil.copyfile(road, copy)
        scene = scene._replace(road=scene.road._replace(source=str(copy.resolve())))
    return save_scene(scene, out)
