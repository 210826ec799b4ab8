"""KITTI clips for the study: the paper's target rule, the clip's truth, and its simulated crowd.

The paper's protocol on KITTI: 10 frames at 2 fps (every 5th frame of the 10 Hz
video) with one moving Car or Van per clip; :func:`select_target` makes the
paper's choice deterministic.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..annotations import (
    save_annotations,
)
from ..errors import InputError
from ..estimators.moving_camera import camera_motion, frame_poses
from ..geometry import (
    Camera,
    Dimensions,
    camera_from_ground_rotation,
    cuboid_corners,
    ground_cuboid_corners,
    project_points,
)
from ..kitti import KittiLabels, read_kitti_calib, read_labels, read_oxts_poses, sequence_paths, truth_tracks
from ..lens import Distortion
from ..tracks import Track, Tracks, save_tracks
from .crowd import KITTI_FPS, CrowdModel, CrowdSimulation, Distractor, Visibility, simulate_crowd_detail

SAMPLED_FRAMES = 10
SAMPLE_STEP = 5
"""The paper's protocol on KITTI: 10 frames at 2 fps, i.e. every 5th frame of the 10 Hz video."""
TARGET_KINDS = ("Car", "Van")
DISTRACTOR_KINDS = ("Car", "Van", "Truck")
MIN_TRAVEL_M = 3.0
"""A target is *moving* when its bottom centre travels more than this in the world over the sampled span [m]."""


class TargetChoice(NamedTuple):
    """The target selected in one clip (``track_id`` None when the clip is excluded) and why.

    ``excluded`` lists every other Car/Van track with the reason it was not chosen.
    """

    sequence: str
    track_id: int | None
    frames: tuple[int, ...]
    reason: str
    excluded: tuple[tuple[int, str], ...]


class Viewpoint(NamedTuple):
    """Where the study's virtual camera sees a clip from: ``height`` [m] over the ground, ``pitch`` and
    ``roll`` [rad] (:mod:`popup.geometry`'s ground attitude).  ``None`` height: KITTI's own camera.
    ``lens``: the crowd sees the frames through this distortion, and the annotations give it with the
    true focal length (a calibrated camera); ``f_known`` gives the focal length without a lens.
    ``reference``: the viewpoint the study compares it with.  ``f``: the virtual camera's focal length
    [px] (None: KITTI's), at KITTI's place when ``height`` is None; ``image_size`` its frames (None:
    :data:`VIRTUAL_IMAGE_SIZE` with KITTI's cx; given: principal point at the centre) [px].  ``static``:
    the camera stands where KITTI's was at the clip's first frame (a traffic camera on a pole) instead of
    riding with the ego vehicle."""

    name: str
    height: float | None = None
    pitch: float = 0.0
    roll: float = 0.0
    lens: Distortion | None = None
    f_known: bool = False
    reference: str = "level"
    f: float | None = None
    image_size: tuple[int, int] | None = None
    static: bool = False


KITTI_CAMERA_HEIGHT = 1.65
"""Height of KITTI's cameras over the road [m] (the KITTI setup description)."""
VIRTUAL_IMAGE_SIZE = (1242, 1000)
"""The virtual camera's image [px]: KITTI's width and focal length, taller so a pitched view keeps the
vehicles a level 375-px-high image would hold (principal point in the middle of its height)."""
LEVEL = Viewpoint("level")
BARREL_LENS = Distortion("opencv", (-0.28, 0.07, 0.0, 0.0, 0.0))
"""A strong wide-angle barrel distortion on KITTI's intrinsics: the image corners move 243 px."""
FOCAL_VIEWPOINTS = (Viewpoint("wide-560px", f=560.0), Viewpoint("tele-930px", f=930.0),
                    Viewpoint("1080p", f=721.5377 * 1920 / 1242, image_size=(1920, 1080)))
"""A level camera at KITTI's place with another focal length [px] (frames :data:`VIRTUAL_IMAGE_SIZE`): a wider
and a narrower lens, and a 1920 x 1080 camera with the field of view of KITTI's 721.5-px clips (f 1115 px,
above the paper's 1000-px bound).  KITTI's
721.5 px lies near the centre of f's log-uniform prior (its 53rd percentile over 500-1000 px), so KITTI
alone cannot tell a calibrated spread from one that leans on the prior's centre; 560 and 930 px are at
its 16th and 90th (:data:`PRIOR_SPREAD`)."""
PRIOR_SPREAD = ("level", "wide-560px", "tele-930px")
"""The viewpoints whose true focal lengths spread over f's prior (16th, 53rd and 90th percentiles): the
study's calibration across them is the one a camera of unknown f can expect."""
STATIC_POLES = (Viewpoint("static-pole-15deg", 6.0, float(np.radians(15.0)), static=True),
                Viewpoint("static-pole-30deg", 6.0, float(np.radians(30.0)), static=True),
                Viewpoint("static-pole-15deg-calibrated", 6.0, float(np.radians(15.0)), f_known=True,
                          reference="calibrated", static=True),
                Viewpoint("static-pole-30deg-calibrated", 6.0, float(np.radians(30.0)), f_known=True,
                          reference="calibrated", static=True))
"""Traffic cameras: 6 m up, pitched 15 and 30 degrees, standing where KITTI's camera was at the clip's first
frame while the vehicles drive past (the ego's motion taken out with its oxts poses); f unknown, and given."""
VIEWPOINTS = (LEVEL, Viewpoint("pole-15deg", 6.0, float(np.radians(15.0))),
              Viewpoint("pole-30deg", 6.0, float(np.radians(30.0))),
              Viewpoint("calibrated", f_known=True),
              Viewpoint("lens", lens=BARREL_LENS, f_known=True, reference="calibrated"),
              Viewpoint("pole-15deg-calibrated", 6.0, float(np.radians(15.0)), f_known=True, reference="calibrated"),
              Viewpoint("pole-30deg-calibrated", 6.0, float(np.radians(30.0)), f_known=True, reference="calibrated"),
              *STATIC_POLES, *FOCAL_VIEWPOINTS)
"""KITTI's camera; a camera raised to 6 m and pitched down 15 and 30 degrees, riding with the ego; KITTI's
camera with its focal length given, and the same through :data:`BARREL_LENS`; the two poles with the focal
length given (a calibrated camera whose mounting is unknown); :data:`STATIC_POLES`;
:data:`FOCAL_VIEWPOINTS`.  Those with f given are compared with ``calibrated``: with f unknown a pitch is
partly traded for a focal length (the lines of one car pin neither well), and the ratio would mix the two."""


class KittiClip(NamedTuple):
    """Everything the simulator needs about one clip, read once (``attitude``: the camera's true
    ``(pitch, roll)`` over the ground [rad], None for KITTI's own level camera)."""

    sequence: str
    camera: Camera
    choice: TargetChoice
    truth: Tracks | None
    visibility: dict[tuple[str, int], Visibility]
    distractors: dict[int, tuple[Distractor, ...]]
    frame_images: dict[int, Path]
    attitude: tuple[float, float] | None = None
    viewpoint: str = "level"
    lens: Distortion | None = None
    f_known: bool = False
    poses: NDArray[np.float64] | None = None  # (frames, 4, 4) world from camera 0 (oxts), by frame number


def select_target(labels: KittiLabels, world_from_cam0: NDArray, sequence: str) -> TargetChoice:
    """The paper's target rule, made deterministic.

    Candidates are Car/Van tracks labelled in all 10 frames ``s, s+5, ..., s+45``
    for some start ``s`` (the earliest such ``s`` is used) that are *moving*:
    their bottom centre travels more than :data:`MIN_TRAVEL_M` in the world
    between the first and last sampled frame (ego motion removed with the oxts
    poses).  Of the candidates, the one with the tallest median 2D box over its
    sampled frames (the most visible vehicle) is chosen; ties go to the lowest id.
    """
    span = SAMPLE_STEP * (SAMPLED_FRAMES - 1)
    candidates, excluded = [], []
    kinds = np.isin(labels.kind, TARGET_KINDS)
    for tid in np.unique(labels.track_id[kinds]):
        rows = labels.select(kinds & (labels.track_id == tid))
        labelled = set(rows.frame.tolist())
        starts = [s for s in sorted(labelled) if all(s + k * SAMPLE_STEP in labelled for k in range(SAMPLED_FRAMES))]
        if not starts:
            excluded.append((int(tid), f"not labelled in {SAMPLED_FRAMES} frames at 2 fps "
                                       f"(labelled frames {rows.frame.min()}-{rows.frame.max()}, "
                                       f"{len(labelled)} in all)"))
            continue
        frames = tuple(starts[0] + k * SAMPLE_STEP for k in range(SAMPLED_FRAMES))
        ends = [int(np.flatnonzero(rows.frame == fr)[0]) for fr in (frames[0], frames[-1])]
        world = [world_from_cam0[fr] @ np.append(rows.location[k], 1.0) for fr, k in zip((frames[0], frames[-1]), ends)]
        travel = float(np.linalg.norm(world[1][:3] - world[0][:3]))
        if travel <= MIN_TRAVEL_M:
            excluded.append((int(tid), f"not moving ({travel:.1f} m in {span / KITTI_FPS:.1f} s)"))
            continue
        sampled = np.isin(rows.frame, frames)
        height = float(np.median(rows.bbox[sampled, 3] - rows.bbox[sampled, 1]))
        candidates.append((-height, int(tid), frames, travel))
    if not candidates:
        return TargetChoice(sequence, None, (), "no moving Car/Van labelled in 10 frames at 2 fps", tuple(excluded))
    candidates.sort()
    neg_h, tid, frames, travel = candidates[0]
    for h, other, _, _ in candidates[1:]:
        excluded.append((other, f"moving, but smaller (median box {-h:.0f} px vs {-neg_h:.0f} px)"))
    reason = (f"{labels.kind[labels.track_id == tid][0]}, moves {travel:.1f} m, median box height {-neg_h:.0f} px, "
              f"frames {frames[0]}-{frames[-1]}")
    return TargetChoice(sequence, tid, frames, reason, tuple(sorted(excluded)))


def check_sequence(kitti_root: str | Path, sequence: str):
    root = Path(kitti_root)
    if not root.is_dir():
        raise InputError(root, "--kitti", "no such KITTI tracking folder")
    try:
        seq = f"{int(sequence):04d}"
    except ValueError:
        raise InputError(None, "--sequence", f"expected a sequence number like 0004, found '{sequence}'") from None
    paths = sequence_paths(root, seq)
    for p in (paths.labels, paths.calib, paths.oxts):
        if not p.is_file():
            raise InputError(p, "--sequence", f"sequence {seq} not found (missing {p.parent.name}/{p.name})")
    return seq, paths


def load_clip(kitti_root: str | Path, sequence: str, track_ids: list[int] | None = None,
              frames: list[int] | None = None) -> KittiClip:
    """Read one KITTI clip, select its target (or use ``track_ids`` at ``frames``) and gather
    the truth, KITTI visibility, distractor vehicles and frame images."""
    seq, paths = check_sequence(kitti_root, sequence)
    labels = read_labels(paths.labels)
    calib = read_kitti_calib(paths.calib)
    cam2_from_cam0 = np.eye(4)
    cam2_from_cam0[:3, 3] = calib.t_cam2
    poses = read_oxts_poses(paths.oxts, paths.calib).world_from_camera @ cam2_from_cam0  # world from camera 0
    choice = select_target(labels, poses, seq)
    if track_ids is None:
        track_ids = [] if choice.track_id is None else [choice.track_id]
        frames = list(choice.frames)
    if not track_ids:
        return KittiClip(seq, calib.camera, choice, None, {}, {}, {})
    assert frames is not None  # given with track_ids, or the chosen target's
    truth = truth_tracks(labels, calib, track_ids, frames, fps=KITTI_FPS)
    visibility, distractors, images = {}, {}, {}
    for fr in frames:
        here = labels.select(labels.frame == fr)
        for tid, trunc, occ in zip(here.track_id, here.truncated, here.occluded):
            if tid in track_ids:
                visibility[(f"kitti-{tid}", fr)] = Visibility(float(trunc), int(occ))
        others = np.isin(here.kind, DISTRACTOR_KINDS) & ~np.isin(here.track_id, track_ids)
        found = []
        for k in np.flatnonzero(others):
            state = np.append(here.location[k] + calib.t_cam2, here.rotation_y[k])
            dims = Dimensions(*here.dimensions[k])
            if np.all(cuboid_corners(state[0], state[1], state[2], state[3], dims)[:, 2] > 0.5):
                found.append(Distractor(state, dims))
        distractors[fr] = tuple(found)
        image = paths.images / f"{fr:06d}.png"
        if image.is_file():
            images[fr] = image
    return KittiClip(seq, calib.camera, choice, truth, visibility, distractors, images, poses=poses)


def seen_from(clip: KittiClip, view: Viewpoint) -> KittiClip:
    """The clip's vehicles re-seen by a virtual camera ``view.height`` [m] over the road, pitched and rolled.

    The virtual camera rides where KITTI's camera does (same place on the ego vehicle, raised), so the
    vehicles keep their distances and motion and only the viewpoint changes.  KITTI's boxes are upright
    in KITTI's camera frame, which is therefore the ground frame (KITTI's camera is level by
    construction of its labels).  Truth states and distractors are moved into the virtual camera's
    frame (yaw about the ground normal is unchanged); truncation is recomputed for the virtual image;
    occlusion keeps KITTI's label (a higher camera sees over more, so this errs towards harder); no
    frame images (KITTI's pictures are not of this view).  ``LEVEL`` returns the clip as it is.
    """
    virtual = view.height is not None or view.f is not None or view.image_size is not None or view.static
    if clip.truth is None or (not virtual and view.lens is None and not view.f_known):
        return clip
    if not virtual:
        # KITTI's camera itself; through a lens KITTI's (rectified) pictures are not what the crowd saw.
        return clip._replace(lens=view.lens, f_known=view.f_known, viewpoint=view.name,
                             frame_images=clip.frame_images if view.lens is None else {})
    rot = camera_from_ground_rotation(view.pitch, view.roll)
    height = KITTI_CAMERA_HEIGHT if view.height is None else view.height
    centre = np.array([0.0, -(height - KITTI_CAMERA_HEIGHT), 0.0])  # in KITTI's camera frame (y down)
    W, H = VIRTUAL_IMAGE_SIZE if view.image_size is None else view.image_size
    cx = clip.camera.cx if view.image_size is None else W / 2.0
    cam = Camera(clip.camera.f if view.f is None else view.f, cx, H / 2.0, W, H)

    first = int(clip.truth.tracks[0].frames[0])
    still = _still_camera(clip, first) if view.static else None

    def move(state: NDArray, frame: int) -> NDArray:
        out = np.array(state, dtype=float)
        if still is not None:
            out = still(out, frame)
        out[..., :3] = (out[..., :3] - centre) @ rot.T
        return out

    def moved_track(t: Track) -> Track:
        states = np.array([move(st, int(fr)) for st, fr in zip(t.states, t.frames)])
        states[:, 4] = cam.f  # the virtual camera's focal length, not KITTI's
        return t._replace(states=states)

    tracks = tuple(moved_track(t) for t in clip.truth.tracks)
    truth = clip.truth._replace(camera=cam, tracks=tracks)
    visibility = {}
    for t in tracks:
        for fr, state in zip(t.frames, t.states):
            corners = ground_cuboid_corners(state[0], state[1], state[2], state[3], t.dimensions, rot)
            px = project_points(corners, cam.f, cam.cx, cam.cy)
            lo, hi = px.min(0), px.max(0)
            inside = np.clip(hi, 0, (W, H)) - np.clip(lo, 0, (W, H))
            area = float(np.prod(hi - lo)) if np.all(np.isfinite(px)) else np.inf
            kept = float(np.prod(np.maximum(inside, 0.0))) / area if area > 0 else 0.0
            old = clip.visibility.get((t.target, int(fr)), Visibility(0.0, 0))
            visibility[(t.target, int(fr))] = Visibility(float(np.clip(1.0 - kept, 0.0, 1.0)), old.occluded)
    distractors = {}
    for fr, others in clip.distractors.items():
        moved = [Distractor(move(d.state, int(fr)), d.dimensions) for d in others]
        distractors[fr] = tuple(d for d in moved if np.all(ground_cuboid_corners(
            d.state[0], d.state[1], d.state[2], d.state[3], d.dimensions, rot)[:, 2] > 0.5))
    return clip._replace(camera=cam, truth=truth, visibility=visibility, distractors=distractors, frame_images={},
                         attitude=(view.pitch, view.roll), viewpoint=view.name, f_known=view.f_known)


def _still_camera(clip: KittiClip, first: int) -> Callable[[NDArray, int], NDArray]:
    """A map of a state ``(x, y, z, yaw)`` in KITTI's camera frame at ``frame`` [m, rad] to the same state
    in KITTI's camera frame at frame ``first``, with the ego's motion over the ground (its heading and
    position, :func:`popup.estimators.moving_camera.camera_motion`) taken out.  The motion is camera 0's
    (:attr:`KittiClip.poses`) applied to the labels' camera-2 coordinates, 6 cm to its side, and kept
    planar: on 0000's turning target within 7 cm of the full 3-D motion of camera 2."""
    if clip.poses is None or clip.truth is None:
        raise InputError(None, "viewpoint", f"KITTI {clip.sequence}: a static camera needs the ego's oxts poses")
    frames = sorted({int(fr) for t in clip.truth.tracks for fr in t.frames} | set(clip.distractors))
    index = {fr: k for k, fr in enumerate([first, *[f for f in frames if f != first]])}
    motion = camera_motion(clip.poses[list(index)], np.eye(3))
    poses = frame_poses(motion)

    def still(state: NDArray, frame: int) -> NDArray:
        pose = poses[index[frame]]
        out = np.array(state, dtype=float)
        out[:3] = pose.from_frame(out[:3, None])[:, 0]
        out[3] = np.angle(np.exp(1j * (out[3] + pose.heading)))  # KITTI's rotation_y in (-pi, pi]
        return out

    return still


def simulate_clip(clip: KittiClip, model: CrowdModel, seed: int) -> CrowdSimulation:
    """Simulated crowd work on a loaded clip (its target must have been found)."""
    if clip.truth is None:
        raise InputError(None, f"sequence {clip.sequence}", f"no target: {clip.choice.reason}")
    cam = clip.truth.camera
    sim = simulate_crowd_detail(clip.truth, (cam.width, cam.height), model=model, seed=seed,
                                frame_images=clip.frame_images, visibility=clip.visibility,
                                distractors=clip.distractors, video_id=f"kitti-{clip.sequence}",
                                attitude=clip.attitude, lens=clip.lens)
    if clip.f_known:
        ann = sim.annotations
        sim = sim._replace(annotations=ann._replace(camera=ann.camera._replace(f=cam.f)))
    return sim


def simulate_kitti_sequence(kitti_root: str | Path, sequence: str, out: str | Path, *, seed: int = 0,
                            self_filter: float | None = None) -> list[Path]:
    """``popup simulate-crowd``: write simulated ``annotations`` to ``out`` and ``truth.json`` beside it.

    ``self_filter`` forces that fraction of entries self-filtered (the
    missing-annotation study).  Returns the paths written.
    """
    if self_filter is not None and not 0.0 <= self_filter < 1.0:
        raise InputError(None, "--self-filter", f"expected a fraction in [0, 1), found {self_filter}")
    clip = load_clip(kitti_root, sequence)
    sim = simulate_clip(clip, replace(CrowdModel.paper(), self_filter=self_filter), seed)
    out = Path(out)
    truth_path = out.parent / "truth.json"
    if clip.truth is None:
        raise InputError(out, "", f"no target in sequence {clip.sequence}: {clip.choice.reason}")
    save_annotations(sim.annotations, out)
    save_tracks(clip.truth, truth_path)
    return [out, truth_path]
