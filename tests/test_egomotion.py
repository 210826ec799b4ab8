"""Ego-motion from the video itself, measured on KITTI 0001's real frames against its oxts poses.

kitti-0001: 31 frames at 10 fps, the car drives 32.6 m almost straight past parked cars.  The
intrinsics are the sequence's calibration; the camera's height is KITTI's 1.65 m; its pitch and
roll over the road are estimated.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from popup.egomotion import (
    _feature_tracks,
    _ground_region,
    _VehicleBoxes,
    compare_poses,
    egomotion_cli,
    estimate_egomotion,
    folder_frames,
    frames_between,
    ground_normal,
    summary,
)
from popup.errors import InputError
from popup.geometry import Camera
from popup.kitti import read_kitti_calib, read_oxts_poses
from popup.poses import read_pose_csv
from popup.tracks import load_tracks

SCENE = Path(__file__).resolve().parent.parent / "scenes" / "kitti-0001"


@pytest.fixture(scope="module")
def kitti():
    calib = read_kitti_calib(SCENE / "calib.txt")
    truth = read_oxts_poses(SCENE / "oxts.txt", SCENE / "calib.txt")
    return calib.camera, truth, folder_frames(SCENE / "frames")


@pytest.fixture(scope="module")
def motion(kitti):
    camera, _, frames = kitti
    return estimate_egomotion(frames, camera, camera_height_m=1.65, progress=False)


@pytest.mark.slow
def test_translation_error_on_kitti_0001(kitti, motion):
    """The issue's pass line: translation error under 3% of the distance travelled.

    Measured (bench/bench_egomotion.py): end point 2.43% (0.44 m short along the path, 0.66 m across
    it), mean over the frames 1.1%, rotation 0.25 degrees; sub-clips of 11 and 16 frames put the
    scale within -2.1..+0.6%.  Most of the across-track part is the oxts' own: carried through the
    oxts poses, the three parked cars miss their KITTI labels by 0.5-0.7 m sideways, through these
    poses by 0.06-0.23 m.  The method is deterministic, so the margin below the 3% line is the
    method's; the mean over frames is held at 2%.
    """
    _, truth, frames = kitti
    assert list(motion.frames) == [i for i, _ in frames]
    err = compare_poses(motion.world_from_camera, truth.world_from_camera[motion.frames])
    assert err.distance_m == pytest.approx(32.65, abs=0.01)
    assert err.end_ratio < 0.03
    assert err.mean_ratio < 0.02
    assert err.max_rotation_deg < 0.5
    assert abs(motion.step_m.sum() / err.distance_m - 1) < 0.03  # the scale, from the road at 1.65 m
    assert 0 < motion.scale_std < 0.01  # statistical only: measured 0.25%, the real error is larger
    assert "31 camera poses, frames 0..30" in summary(motion) and "statistical" in summary(motion)


@pytest.mark.slow
def test_world_frame_convention(motion):
    """First camera on the ground's world frame: at (0, 0, h), looking along +x, level within a degree."""
    first = motion.world_from_camera[0]
    np.testing.assert_allclose(first[:3, 3], [0, 0, 1.65], atol=1e-9)
    optical_axis = first[:3, :3] @ [0, 0, 1]
    assert optical_axis[0] > 0.999 and abs(optical_axis[1]) < 1e-9
    assert abs(motion.pitch) < math.radians(1.0) and abs(motion.roll) < math.radians(1.0)
    # The car drives forward along +x and stays near the first frame's road plane (measured 16 cm
    # lower after 32 m, a 0.3-degree change of slope; the oxts put it 20 cm lower in the first camera's frame).
    last = motion.world_from_camera[-1, :3, 3]
    assert last[0] > 30 and abs(last[1]) < 0.5 and abs(last[2] - 1.65) < 0.3
    assert motion.rms_px < 1.5


def test_vehicle_boxes_are_masked(kitti):
    """No feature is tracked inside an annotated vehicle's box (interpolated between sampled frames)."""
    camera, _, frames = kitti
    truth = load_tracks(SCENE / "truth.json", family="popup.truth")
    sampled = truth._replace(tracks=tuple(t._replace(frames=t.frames[::5], times=t.times[::5], states=t.states[::5],
                                                     std=t.std[::5], status=t.status[::5],
                                                     lines_used=t.lines_used[::5]) for t in truth.tracks))
    boxes = _VehicleBoxes(sampled, camera)
    assert len(boxes.at(2)) == 3 and boxes.at(200) == []
    images = ((i, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)) for i, p in frames[:8])
    region = _ground_region(camera, ground_normal(0.0, 0.0), 1.65)
    obs, index = _feature_tracks(images, boxes, region, progress=False)
    for k, frame in enumerate(index):
        px = obs.px[obs.frame == k]
        for u0, v0, u1, v1 in boxes.at(int(frame)):
            inside = (px[:, 0] >= u0) & (px[:, 0] <= u1) & (px[:, 1] >= v0) & (px[:, 1] <= v1)
            assert not np.any(inside)
    unmasked, _ = _feature_tracks(((i, cv2.imread(str(p), 0)) for i, p in frames[:8]), _VehicleBoxes(None, camera),
                                  region, progress=False)
    assert len(unmasked.frame) > len(obs.frame)  # the cars had corners


@pytest.fixture(scope="module")
def short_clip(tmp_path_factory):
    """Frames 0-10 of kitti-0001 as a folder and as an mp4v video (the codec moves corners a little)."""
    root = tmp_path_factory.mktemp("clip")
    folder = root / "frames"
    folder.mkdir()
    for i in range(11):
        shutil.copy(SCENE / "frames" / f"{i:06d}.png", folder / f"{i:06d}.png")
    video = root / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (1242, 374))
    for i in range(11):
        writer.write(cv2.imread(str(folder / f"{i:06d}.png"))[:374])  # even height: mp4v drops an odd last row
    writer.release()
    camera_file = root / "camera.json"
    calib = read_kitti_calib(SCENE / "calib.txt").camera
    camera_file.write_text('{"format": "popup.camera/1", "f": %r, "cx": %r, "cy": %r, "image_size": [1242, %d]}'
                           % (calib.f, calib.cx, calib.cy, 375))
    video_camera = root / "video-camera.json"
    video_camera.write_text('{"format": "popup.camera/1", "f": %r, "cx": %r, "cy": %r, "image_size": [1242, 374]}'
                            % (calib.f, calib.cx, calib.cy))
    return folder, video, camera_file, video_camera


def test_cli_writes_the_pose_csv(short_clip, kitti, tmp_path):
    folder, video, camera_file, video_camera = short_clip
    _, truth, _ = kitti
    out = tmp_path / "ego.csv"
    motion = egomotion_cli(folder, None, out, camera_file=camera_file, progress=False)
    poses = read_pose_csv(out)
    assert list(poses.frames) == list(range(11))
    np.testing.assert_allclose(poses.world_from_camera, motion.world_from_camera, atol=1e-6)
    err = compare_poses(poses.world_from_camera, truth.world_from_camera[:11])
    assert err.end_ratio < 0.03  # measured 1.2% on this 1-second clip
    out_video = tmp_path / "ego-video.csv"
    from_video = egomotion_cli(video, None, out_video, camera_file=video_camera, progress=False)
    assert list(read_pose_csv(out_video).frames) == list(range(11))
    err = compare_poses(from_video.world_from_camera, truth.world_from_camera[:11])
    # Measured 10.5%: OpenCV's mp4v at its default bitrate smears the road's fine texture, whose
    # tracks carry the scale.  A check that video decoding works, not a claim about compressed video.
    assert err.end_ratio < 0.15


def _tracks_file(path: Path, last_frame: int) -> Path:
    """KITTI's truth of kitti-0001 as a ``popup.tracks/1`` file sampled every 5 frames up to ``last_frame``."""
    from popup.tracks import save_tracks

    truth = load_tracks(SCENE / "truth.json", family="popup.truth")
    keep = [t._replace(**{k: getattr(t, k)[(t.frames % 5 == 0) & (t.frames <= last_frame)]
                          for k in ("frames", "times", "states", "std", "lines_used")},
                       status=tuple(np.array(t.status)[(t.frames % 5 == 0) & (t.frames <= last_frame)]))
            for t in truth.tracks]
    save_tracks(truth._replace(format="popup.tracks/1", method="pf", tracks=tuple(keep)), path)
    return path


def test_cli_takes_the_camera_from_the_tracks(short_clip, tmp_path):
    folder, *_ = short_clip
    tracks = _tracks_file(tmp_path / "tracks.json", 10)
    out = tmp_path / "ego.csv"
    motion = egomotion_cli(folder, tracks, out, progress=False)
    assert list(read_pose_csv(out).frames) == list(range(11))
    assert motion.world_from_camera[-1, 0, 3] > 9  # about 11 m forward in 1 s


# --- bad input: one line, nothing written -------------------------------------------------------

def _fails(match: str, *args, **kwargs) -> InputError:
    out = args[2]
    with pytest.raises(InputError, match=match) as info:
        egomotion_cli(*args, progress=False, **kwargs)
    assert "\n" not in str(info.value)
    assert not Path(out).exists()
    return info.value


def test_undecodable_video(short_clip, tmp_path):
    _, _, camera_file, _ = short_clip
    video = tmp_path / "crash.mp4"
    video.write_bytes(np.random.default_rng(0).integers(0, 256, 50000, dtype=np.uint8).tobytes())
    error = _fails("OpenCV cannot decode this video", video, None, tmp_path / "ego.csv", camera_file=camera_file)
    assert error.file == str(video)


def test_too_few_frames(short_clip, tmp_path):
    _, _, camera_file, _ = short_clip
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(SCENE / "frames" / "000000.png", one / "000000.png")
    _fails("at least 2 frames, the folder has 1", one, None, tmp_path / "ego.csv", camera_file=camera_file)
    with pytest.raises(InputError, match="at least 2 frames, got 1"):
        estimate_egomotion([(0, one / "000000.png")], read_kitti_calib(SCENE / "calib.txt").camera, progress=False)


def test_motion_that_cannot_be_estimated(short_clip, tmp_path):
    """Blank frames: nothing to track."""
    _, _, camera_file, _ = short_clip
    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(3):
        cv2.imwrite(str(blank / f"{i:06d}.png"), np.full((375, 1242), 90, np.uint8))
    error = _fails("only 0 points could be tracked", blank, None, tmp_path / "ego.csv", camera_file=camera_file)
    assert error.path == "frames 0-1"


def test_frames_of_another_size(short_clip, tmp_path):
    folder, _, _, video_camera = short_clip
    _fails("image is 1242x375, the camera's is 1242x374", folder, None, tmp_path / "ego.csv", camera_file=video_camera)


def test_no_camera(short_clip, tmp_path):
    folder, *_ = short_clip
    _fails("give --tracks or --camera", folder, None, tmp_path / "ego.csv")


def test_missing_source_and_out_folder(short_clip, tmp_path):
    folder, _, camera_file, _ = short_clip
    _fails("video or frames folder not found", tmp_path / "none.mp4", None, tmp_path / "ego.csv",
           camera_file=camera_file)
    with pytest.raises(InputError, match="is a folder"):
        egomotion_cli(folder, None, tmp_path, camera_file=camera_file, progress=False)


@pytest.mark.parametrize("kwargs, match", [
    ({"pitch_deg": 95.0}, "pitch: expected an angle in \\(-90, 90\\) degrees, got 95.0"),
    ({"roll_deg": -90.0}, "roll: expected an angle in \\(-90, 90\\) degrees"),
    ({"camera_height_m": -1.65}, "camera_height: expected a positive height"),
    ({"camera_height_m": float("nan")}, "camera_height: expected a positive height"),
])
def test_bad_attitude_or_height(short_clip, tmp_path, kwargs, match):
    folder, _, camera_file, _ = short_clip
    _fails(match, folder, None, tmp_path / "ego.csv", camera_file=camera_file, **kwargs)


def test_tracks_beyond_the_video(short_clip, tmp_path):
    """Tracks whose frames the video does not have: the poses would not cover them."""
    folder, *_ = short_clip
    tracks = _tracks_file(tmp_path / "tracks.json", 30)
    _fails("the tracks need frame 15, which is not in the video's frames 0..10", folder, tracks,
           tmp_path / "ego.csv")


def test_camera_sizes_must_match(tmp_path):
    frames = folder_frames(SCENE / "frames")[:2]
    with pytest.raises(InputError, match="image is 1242x375, the camera's is 640x480"):
        estimate_egomotion(frames, Camera(500.0, 320.0, 240.0, 640, 480), progress=False)


@pytest.mark.slow
def test_through_a_distorting_lens(kitti, tmp_path):
    """The issue's pass line for lenses: frames 0-10 re-imaged through a strong barrel lens (the
    image's sides bow in by up to 70 px) and the lens given: accuracy within 1.1x of the rectified
    frames' (measured 0.89% against 1.21% end-point error).

    Ignoring the lens costs little on this clip (0.91%): a radial lens centred on the principal point
    bends the flow of a camera driving straight ahead only along its radial lines, which is where it
    already points; a turn or a decentred lens would show it.  So this is no test that the lens matters.
    """
    from popup.lens import Distortion, image_grid, max_displacement_px, undistort_points

    camera, truth, frames = kitti
    lens = Distortion("opencv", (-0.12, 0.03, 0.0, 0.0, 0.0))
    assert max_displacement_px(camera, lens) > 60
    source = image_grid(camera._replace(width=camera.width - 1, height=camera.height - 1), 1.0)
    ideal = undistort_points(source, camera, lens).astype(np.float32).reshape(camera.height, camera.width, 2)
    warped = []
    for i, path in frames[:11]:
        image = cv2.remap(cv2.imread(str(path), cv2.IMREAD_GRAYSCALE), ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR)
        cv2.imwrite(str(tmp_path / f"{i:06d}.png"), image)
        warped.append((i, tmp_path / f"{i:06d}.png"))
    with_lens = estimate_egomotion(warped, camera, lens, progress=False)
    rectified = estimate_egomotion(frames[:11], camera, progress=False)
    err_lens = compare_poses(with_lens.world_from_camera, truth.world_from_camera[:11])
    err_rect = compare_poses(rectified.world_from_camera, truth.world_from_camera[:11])
    assert err_lens.end_ratio < 1.1 * err_rect.end_ratio
    assert err_lens.max_rotation_deg < 0.3


def test_vehicle_behind_the_camera_masks_nothing(kitti):
    """A labelled car behind the camera (KITTI labels some) must not mask the image; one beside it masks
    only what it covers, inside the image."""
    camera, _, _ = kitti
    truth = load_tracks(SCENE / "truth.json", family="popup.truth")
    car = truth.tracks[0]
    behind = car._replace(states=car.states * np.array([1, 1, -1, 1, 1]))  # z -> -z: behind the camera
    beside = car._replace(states=np.tile([2.0, 1.65, 1.0, 0.0, camera.f], (len(car.frames), 1)))
    assert _VehicleBoxes(truth._replace(tracks=(behind,)), camera).at(5) == []
    (u0, v0, u1, v1), = _VehicleBoxes(truth._replace(tracks=(beside,)), camera).at(5)
    assert 0 <= u0 < u1 <= camera.width and 0 <= v0 < v1 <= camera.height
    assert (u1 - u0) * (v1 - v0) < 0.5 * camera.width * camera.height


def test_frames_between():
    frames = frames_between(SCENE / "frames", 5, 12)
    assert [i for i, _ in frames] == list(range(5, 13))
    assert frames[0][1].name == "000005.png"
