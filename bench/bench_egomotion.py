"""Ego-motion from the video of kitti-0001 (31 frames, 10 fps) against its oxts poses.

    .venv/bin/python bench/bench_egomotion.py [--scene scenes/kitti-0001] [--pitch-known]
    .venv/bin/python bench/bench_egomotion.py --kitti ../shared/data/kitti_tracking --sequence 0000
    .venv/bin/python bench/bench_egomotion.py --scenes   # the dash-cam path, auto poses vs oxts, both filters

Prints the distance travelled, the end-point and mean per-frame translation
errors relative to it, the rotation errors [deg] and the run time.  The
issue's pass line: translation error under 3% of the distance travelled.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from popup.egomotion import compare_poses, estimate_egomotion, kitti_attitude
from popup.kitti import read_kitti_calib, read_labels, read_oxts_poses, truth_tracks
from popup.tracks import load_tracks


def parked_car_errors(world_from_camera: np.ndarray, truth_path: Path) -> list[tuple[str, np.ndarray]]:
    """Where each labelled (parked) car of ``truth_path`` should be at its last frame if it stood still,
    carried from its first frame through the poses, minus where KITTI labels it [m, camera frame]:
    a check of the poses independent of the oxts and of the IMU-to-camera calibration."""
    out = []
    for track in load_tracks(truth_path, family="popup.truth").tracks:
        rel = np.linalg.inv(world_from_camera[track.frames[-1]]) @ world_from_camera[track.frames[0]]
        moved = rel @ np.append(track.states[0, :3], 1.0)
        out.append((track.target, moved[:3] - track.states[-1, :3]))
    return out


def _world_errors(scene_path: Path, truth) -> np.ndarray:
    """Every car's bottom-centre distance [m] from the truth scene's, over the times both have it."""
    from popup.scene import load_scene

    scene, out = load_scene(scene_path), []
    for a in scene.actors:
        if a.kind == "car":
            b = truth.actor(a.id)
            k = a.present & b.present
            out.append(np.linalg.norm(a.pose[k, :2] - b.pose[k, :2], axis=1))
    return np.concatenate(out)


def dashcam_scenes(sample: Path) -> None:
    """The dash-cam path on ``sample`` two ways, each with ``auto`` poses (estimated from the video) against
    the oxts poses: the camera frame's filter then ``popup scene --ego-poses auto`` / ``oxts``, and the
    world's filter, ``popup reconstruct --ego-poses auto`` / ``oxts`` then ``popup scene``.  Prints the
    cars' median world error [m] with each, their ratio (issue 10's line: 1.5x), the estimated ego path's
    end-point error over the distance travelled (the line: 3%) and the largest contact probability of a
    pair of cars (kitti-0001's are parked: none touches); with KITTI's intrinsics and with the f and
    principal point the annotations give (the crowd's f, estimated from the lines)."""
    import tempfile

    from popup.cli import main as popup
    from popup.scene import load_scene
    from popup.scene_builder import build_scene
    from popup.scene_builder.placement import read_ego_poses
    from popup.tracks import load_tracks

    calib = read_kitti_calib(sample / "calib.txt")
    poses = read_ego_poses(sample / "oxts.txt", sample / "calib.txt")
    truth = build_scene(load_tracks(sample / "truth.json", family="popup.truth"), ego_poses=poses)
    ego_true = truth.actor("ego").pose
    travelled = float(np.linalg.norm(np.diff(ego_true[:, :2], axis=0), axis=1).sum())
    oxts = [str(sample / "oxts.txt"), "--calib", str(sample / "calib.txt")]
    c = calib.camera
    for name, given in (("KITTI's intrinsics", ["--f", str(c.f), "--cx", str(c.cx), "--cy", str(c.cy)]),
                        ("the crowd's f", [])):
        for filtered in ("camera frame", "world"):
            with tempfile.TemporaryDirectory() as tmp:
                out, start, f = Path(tmp), time.perf_counter(), {}
                for poses_from in ("auto", "oxts"):
                    flag = ["--ego-poses", *(["auto"] if poses_from == "auto" else oxts)]
                    rec = out / f"rec-{poses_from}"
                    if filtered == "world" or poses_from == "auto":
                        assert popup(["reconstruct", str(sample / "annotations.json"), *given,
                                      *(flag if filtered == "world" else []), "--out", str(rec), "--quiet"]) == 0
                    else:
                        rec = out / "rec-auto"  # one camera-frame reconstruction, placed both ways
                    placed = [] if filtered == "world" else flag
                    scene = out / f"{poses_from}.json"
                    assert popup(["scene", str(rec / "tracks.json"), *placed, "--out", str(scene)]) == 0
                    f[poses_from] = load_tracks(rec / "tracks.json").camera.f
                e_auto = float(np.median(_world_errors(out / "auto.json", truth)))
                e_oxts = float(np.median(_world_errors(out / "oxts.json", truth)))
                auto = load_scene(out / "auto.json")
                ego = auto.actor("ego").pose
                end = float(np.linalg.norm(ego[-1, :2] - ego_true[-1, :2]))
                contact = max((np.nan if cl.probability is None else cl.probability for cl in auto.collisions),
                              default=0.0)
                print(f"{name}, the {filtered}'s filter (f {f['auto']:.1f} px auto, {f['oxts']:.1f} oxts): cars' "
                      f"median world error {e_auto:.2f} m with auto poses, {e_oxts:.2f} m with the oxts poses "
                      f"({e_auto / e_oxts:.2f}x); ego end-point error {end:.2f} m = {100 * end / travelled:.1f}% "
                      f"of {travelled:.1f} m; largest contact probability {contact:.2f} "
                      f"({time.perf_counter() - start:.0f} s)", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", type=Path, default=Path(__file__).resolve().parent.parent / "scenes" / "kitti-0001")
    parser.add_argument("--kitti", type=Path, help="a KITTI tracking folder (calib/, oxts/, image_02/) instead")
    parser.add_argument("--sequence", default="0000", help="the sequence of --kitti")
    parser.add_argument("--mask-labels", action="store_true",
                        help="mask KITTI's labelled objects, as annotated vehicles' tracks would be (with --kitti)")
    parser.add_argument("--pitch-known", action="store_true",
                        help="give the estimator the camera's true pitch and roll over the road (from oxts)")
    parser.add_argument("--scenes", action="store_true",
                        help="the whole dash-cam path on --scene: reconstruct, popup scene --ego-poses auto against "
                             "the oxts poses, with KITTI's intrinsics and with the crowd's f")
    args = parser.parse_args()
    if args.scenes:
        dashcam_scenes(args.scene)
        return
    if args.kitti:
        calib_path = args.kitti / "calib" / f"{args.sequence}.txt"
        oxts_path = args.kitti / "oxts" / f"{args.sequence}.txt"
        frames_dir = args.kitti / "image_02" / args.sequence
        args.scene = frames_dir  # no truth.json there
    else:
        calib_path, oxts_path, frames_dir = args.scene / "calib.txt", args.scene / "oxts.txt", args.scene / "frames"
    calib = read_kitti_calib(calib_path)
    truth = read_oxts_poses(oxts_path, calib_path)
    frames = [(int(p.stem), p) for p in sorted(frames_dir.glob("*.png"))]
    pitch = roll = None
    if args.pitch_known:
        pitch, roll = kitti_attitude(truth.world_from_camera[0])
    tracks = None
    if args.mask_labels and args.kitti:
        labels = read_labels(args.kitti / "label_02" / f"{args.sequence}.txt")
        index = [i for i, _ in frames]
        seen = (labels.frame >= index[0]) & (labels.frame <= index[-1]) & (labels.track_id >= 0)
        tracks = truth_tracks(labels, calib, sorted({int(t) for t in labels.track_id[seen]}), index)
        print(f"masking {len(tracks.tracks)} labelled objects")
    start = time.perf_counter()
    motion = estimate_egomotion(frames, calib.camera, camera_height_m=1.65, pitch=pitch, roll=roll, tracks=tracks,
                                progress=False)
    seconds = time.perf_counter() - start
    err = compare_poses(motion.world_from_camera, truth.world_from_camera[motion.frames])
    print(f"frames: {len(frames)} ({frames[0][0]}..{frames[-1][0]}), camera f={calib.camera.f:.1f} px")
    print(f"attitude over the road: pitch {motion.pitch * 57.29578:.2f} deg, roll {motion.roll * 57.29578:.2f} deg "
          f"({'given' if args.pitch_known else 'estimated'})")
    print(f"distance travelled (oxts): {err.distance_m:.2f} m, estimated {motion.step_m.sum():.2f} m "
          f"(scale 1-sigma from the road: {100 * motion.scale_std:.2f}%)")
    print(f"end-point translation error: {err.end_error_m:.3f} m = {100 * err.end_ratio:.2f}% of the distance "
          f"({err.end_along_m:+.3f} m along the path, {err.end_across_m:.3f} m across it)")
    print(f"mean per-frame translation error: {err.mean_error_m:.3f} m = {100 * err.mean_ratio:.2f}% of the distance")
    print(f"per-step length error: median {100 * err.step_median_ratio:.2f}%, max {100 * err.step_max_ratio:.2f}%")
    print(f"rotation error: end {err.end_rotation_deg:.3f} deg, max {err.max_rotation_deg:.3f} deg")
    print(f"first guess: {motion.scale_interpolated} of {len(motion.step_m)} steps without their own scale; "
          f"road observations for the scale: {motion.ground_points}; "
          f"bundle adjustment RMS {motion.rms_px:.3f} px")
    if (args.scene / "truth.json").exists():
        print("parked cars carried from their first to their last frame, minus their KITTI label "
              "[m; x right, z ahead]:")
        for name, poses in (("estimated", motion.world_from_camera), ("oxts", truth.world_from_camera)):
            errors = parked_car_errors(poses, args.scene / "truth.json")
            print(f"  {name:9s} " + "; ".join(f"{t}: x {e[0]:+.2f} z {e[2]:+.2f}" for t, e in errors))
    print(f"run time: {seconds:.2f} s ({1000 * seconds / (len(frames) - 1):.0f} ms per step)")


if __name__ == "__main__":
    main()
