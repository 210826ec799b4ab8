"""The ``popup`` command: one subcommand per stage of the flow.

Each subcommand parses its arguments and calls one entry function.  A user's
mistake (:class:`~popup.errors.InputError`) is printed on one line and the
exit code is 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import InputError
from .estimators.engine import ENGINES
from .estimators.reconstruct import METHODS


def _parse_sequences(text: str) -> list[str]:
    """``"0011-0020"`` or ``"0001,0004"`` to a list of 4-digit sequence names."""
    out: list[str] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            if sep:
                out += [f"{i:04d}" for i in range(int(lo), int(hi) + 1)]
            else:
                out.append(f"{int(part):04d}")
        except ValueError:
            raise InputError(None, "--sequences", f"expected e.g. 0011-0020 or 0001,0004, found '{text}'") from None
    return out


# --- reconstruct ---------------------------------------------------------------

def _add_reconstruct(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reconstruct", help="annotations -> outlier filter -> 3D tracks (tracks.json, filtering.json)")
    p.add_argument("annotations", type=Path)
    p.add_argument("--method", choices=METHODS, default="pf")
    p.add_argument("--window", type=int, default=None, help="paper-pf: sampled frames per window (default 3)")
    p.add_argument("--particles", type=int, default=None, help="particles per filter (default: the method's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--engine", choices=ENGINES, default="auto",
                   help="likelihood kernel: numba when installed (auto), or force one")
    p.add_argument("--camera", type=Path, default=None, help="camera file from popup calibrate (f, cx, cy, lens)")
    p.add_argument("--f", type=float, default=None, help="focal length [px]; overrides the file and --camera")
    p.add_argument("--cx", type=float, default=None, help="principal point x [px]; overrides the file and --camera")
    p.add_argument("--cy", type=float, default=None, help="principal point y [px]; overrides the file and --camera")
    p.add_argument("--f-range", default=None, metavar="LO,HI",
                   help="pf: the focal length's prior range [px] when f is unknown (default: 500-1000 px scaled to "
                        "the frames' width, a 64-102 deg horizontal field of view; a 140-deg dash-cam needs less)")
    p.add_argument("--ego-poses", default=None,
                   help="a moving camera's poses at every annotated frame: KITTI oxts (.txt), a pose CSV, or auto "
                        "(estimated from the video frames the annotations point at, as popup egomotion does); pf "
                        "then filters in the world and finds the vehicles that stand still")
    p.add_argument("--camera-height", type=float, default=None,
                   help="with --ego-poses auto: the camera's height over the road [m], the motion's metric scale "
                        "(default: the annotations' camera.height, else KITTI's 1.65)")
    p.add_argument("--calib", type=Path, default=None,
                   help="KITTI calib file for --ego-poses oxts (default: ../calib/<same name>)")
    for motion in ("moving", "parked"):
        p.add_argument(f"--{motion}", action="append", default=[], metavar="ID[,ID]",
                       help=f"with --ego-poses: targets you know are {motion}, whatever their lines favour "
                            "(repeatable; overrides the annotations' targets[].motion)")
    p.add_argument("--out", type=Path, required=True, help="output folder (built whole, then moved into place)")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_reconstruct)


def _pf_with_f_range(text: str, method: str):
    """``pf``'s configuration with the focal prior ``LO,HI`` [px] of ``--f-range``."""
    from .errors import InputError
    from .estimators.pf import PFConfig

    if method != "pf":
        raise InputError(None, "--f-range", f"only --method pf searches the focal length, not {method}")
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(None, "--f-range", f"expected two focal lengths LO,HI [px], found {text!r}") from None
    if not 0.0 < lo < hi < float("inf"):
        raise InputError(None, "--f-range", f"expected 0 < LO < HI [px], found {text!r}")
    return PFConfig(f_bounds=(lo, hi))


def _run_reconstruct(args: argparse.Namespace) -> int:
    from .annotations import load_annotations, with_camera, with_motions
    from .calibration import read_camera_file
    from .egomotion import annotated_egomotion, annotated_frames, ego_poses
    from .egomotion import summary as egomotion_summary
    from .errors import InputError
    from .estimators.reconstruct import EGO_POSES_FILE, reconstruct, save_reconstruction
    from .files import output_folder
    from .poses import EgoPoses
    from .scene_builder.placement import KITTI_CAMERA_HEIGHT, checked_camera_height, read_ego_poses

    ann = load_annotations(args.annotations)
    auto = args.ego_poses == "auto"
    poses = None if args.ego_poses is None or auto else read_ego_poses(Path(args.ego_poses), args.calib)
    if args.camera_height is not None and not auto:
        raise InputError(None, "--camera-height", "sets the scale of --ego-poses auto; give it to popup scene "
                                                  "for a static camera")
    if args.camera is not None:
        cam = read_camera_file(args.camera)
        ann = with_camera(ann, cam.camera.f, cam.camera.cx, cam.camera.cy, cam.distortion, pitch=cam.pitch,
                          roll=cam.roll, height=cam.height, moving=cam.moving)
    ann = with_camera(ann, args.f, args.cx, args.cy)
    ids = {m: [i for text in getattr(args, m) for i in text.split(",") if i] for m in ("moving", "parked")}
    ann = with_motions(ann, ids["moving"], ids["parked"])
    if auto:
        if args.method != "pf":
            raise InputError(None, "--ego-poses", f"only --method pf filters with the camera's poses, not "
                                                  f"{args.method}")
        height = checked_camera_height(args.camera_height) or ann.camera.height
        annotated_frames(ann)  # no frame images: refused before minutes of estimation
    if (ids["moving"] or ids["parked"]) and poses is None and not auto:
        print("popup reconstruct: warning: --moving and --parked choose between the two motion models of a "
              "camera whose poses are known; without --ego-poses every vehicle has one", file=sys.stderr)
    options = None if args.f_range is None else _pf_with_f_range(args.f_range, args.method)
    # The output folder is claimed first: a path that cannot be written fails before minutes of estimation.
    with output_folder(args.out, force=args.force) as tmp:
        def run(ego: EgoPoses | None):
            # Poses scaled through f (auto ones, or a pose CSV from popup egomotion) say so
            # (EgoPoses.scale_focal_px): their parallax cannot tell f.
            return reconstruct(ann, method=args.method, window=args.window, particles=args.particles,
                               seed=args.seed, engine=args.engine, progress=not args.quiet, ego_poses=ego,
                               options=options)

        if auto:
            # The camera frame's filter first, for f and the vehicles to mask; then the world's, with the motion.
            first = run(None).tracks
            motion = annotated_egomotion(ann, first, height or KITTI_CAMERA_HEIGHT, not args.quiet)
            if height is None:
                print(f"popup reconstruct: warning: the camera's height over the road is not known: "
                      f"{KITTI_CAMERA_HEIGHT} m is assumed (KITTI's roof rig) for the metric scale of its motion "
                      "(--camera-height or the annotations' camera.height sets it)", file=sys.stderr)
            poses = ego_poses(motion, tmp / EGO_POSES_FILE, first.camera.f)
        result = run(poses)
        save_reconstruction(result, args.annotations, tmp)
    if auto:
        print(f"egomotion: {egomotion_summary(motion)}")
    for line in result.summary():
        print(line)
    kept = f" and the poses it used, {args.out / EGO_POSES_FILE}" if result.ego_poses is not None else ""
    print(f"wrote {args.out / 'tracks.json'} and {args.out / 'filtering.json'}{kept}")
    return 0


# --- simulate-crowd / evaluate (issue: KITTI study) ------------------------------

def _add_simulate_crowd(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate-crowd", help="KITTI ground truth -> simulated crowd annotations (popup.annotations/1)")
    p.add_argument("--kitti", type=Path, required=True, help="KITTI tracking root (label_02, calib, oxts, image_02)")
    p.add_argument("--sequence", required=True, help="tracking sequence, e.g. 0004")
    p.add_argument("--out", type=Path, required=True, help="annotations file to write; truth goes beside it")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--self-filter", type=float, default=None, help="force this fraction of entries self-filtered")
    p.set_defaults(run=_run_simulate_crowd)


def _run_simulate_crowd(args: argparse.Namespace) -> int:
    from .study.clips import simulate_kitti_sequence

    written = simulate_kitti_sequence(args.kitti, args.sequence, args.out, seed=args.seed,
                                      self_filter=args.self_filter)
    for path in written:
        print(f"wrote {path}")
    return 0


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="the paper's KITTI study: all conditions, metrics, figures, REPORT.md")
    p.add_argument("--kitti", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--sequences", default="0000-0020")
    p.add_argument("--conditions", default=None, help="comma list, e.g. baseline,paper-pf:w3,pf (default: all)")
    p.add_argument("--quick", action="store_true", help="fewer particles and clips (CI)")
    p.add_argument("--viewpoints", default=None,
                   help="comma list of cameras the vehicles are re-seen from, e.g. level,pole-15deg,pole-30deg "
                        "(default: all)")
    p.add_argument("--particles", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true", help="replace an existing report folder")
    p.set_defaults(run=_run_evaluate)


def _run_evaluate(args: argparse.Namespace) -> int:
    from .study.evaluate import evaluate

    conditions = args.conditions.split(",") if args.conditions else None
    viewpoints = [v.strip() for v in args.viewpoints.split(",")] if args.viewpoints else None
    report = evaluate(args.kitti, args.out, sequences=_parse_sequences(args.sequences), conditions=conditions,
                      quick=args.quick, particles=args.particles, seed=args.seed, force=args.force,
                      viewpoints=viewpoints)
    print(f"wrote {report}")
    return 0


def _add_sample_scene(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sample-scene", help="regenerate a shipped sample scene (kitti-0001 or synthetic-crash)")
    p.add_argument("name", choices=("kitti-0001", "synthetic-crash"))
    p.add_argument("--out", type=Path, required=True, help="scene folder, e.g. scenes/kitti-0001")
    p.add_argument("--kitti", type=Path, default=None,
                   help="KITTI tracking root (kitti-0001 is cut from sequence 0001)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true", help="replace an existing synthetic-crash folder")
    p.set_defaults(run=_run_sample_scene)


def _run_sample_scene(args: argparse.Namespace) -> int:
    if args.name == "kitti-0001":
        if args.kitti is None:
            raise InputError(None, "--kitti", "kitti-0001 is cut from KITTI tracking sequence 0001: give --kitti ROOT")
        from .samples.kitti_0001 import make_sample_scene

        path = make_sample_scene(args.kitti, args.out, seed=args.seed)
    else:
        from .samples.synthetic_crash import make_synthetic_crash

        path = make_synthetic_crash(args.out, force=args.force, seed=args.seed)
    print(f"wrote {path}")
    return 0


# --- scene / export / replay / demo (issue: scene builder and exporters) --------

def _add_scene(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scene", help="camera-frame tracks -> world-frame scene (popup.scene/1)")
    p.add_argument("tracks", type=Path)
    p.add_argument("--camera-height", type=float,
                   help="camera height above the ground [m]: required for a static camera; moving: default 1.65")
    p.add_argument("--ego-poses", default=None,
                   help="moving camera: KITTI oxts file (.txt), a pose CSV (frame,x,y,z,roll,pitch,yaw), or auto "
                        "(estimated from the video frames the annotations point at)")
    p.add_argument("--calib", type=Path, default=None,
                   help="KITTI calib file for --ego-poses oxts (default: ../calib/<same name>)")
    p.add_argument("--pitch", type=float, default=None,
                   help="static camera pitch [deg, down positive]; default: estimated")
    p.add_argument("--roll", type=float, default=None, help="static camera roll [deg]; default: estimated")
    p.add_argument("--rate", type=float, default=10.0, help="scene rate [Hz]")
    p.add_argument("--road", type=Path, default=None, help="a SUMO .net.xml or OpenDRIVE .xodr to use as the road")
    p.add_argument("--samples", default="0", help="joint posterior samples to keep in the scene (pf tracks; "
                                                  "collision probabilities are counted over at least 200)")
    p.add_argument("--out", type=Path, required=True)
    p.set_defaults(run=_run_scene)


def _count(text: str, option: str = "--samples", most: int = 10_000) -> int:
    """A whole number of samples from 0 to ``most``, else a one-line error naming ``option``."""
    try:
        n = int(text)
    except ValueError:
        n = -1
    if not 0 <= n <= most:
        raise InputError(None, option, f"expected a whole number of samples from 0 to {most}, found '{text}'")
    return n


def _run_scene(args: argparse.Namespace) -> int:
    from .scene import load_scene
    from .scene_builder import build_scene_cli

    samples = _count(args.samples)
    path = build_scene_cli(args.tracks, out=args.out, camera_height=args.camera_height, ego_poses=args.ego_poses,
                           pitch_deg=args.pitch, roll_deg=args.roll, rate=args.rate, road=args.road,
                           calib=args.calib, samples=samples)
    scene = load_scene(path)
    for warning in scene.source.get("warnings", []):
        print(f"popup scene: warning: {warning}", file=sys.stderr)
    for c in scene.collisions:
        print(c.describe())
    drawn = scene.source.get("samples")
    if isinstance(drawn, dict) and not scene.collisions:
        print(f"no contact in any of {drawn.get('kept')} joint samples")
    print(f"wrote {path}")
    return 0


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="scene -> simulator files (sumo, mujoco, usd, openscenario, highway, kitti)")
    p.add_argument("scene", type=Path)
    p.add_argument("--to", default="sumo,mujoco,usd,openscenario,highway,kitti")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.add_argument("--usd-format", choices=("usda", "usdc", "usdz"), default="usda")
    p.add_argument("--osc-version", choices=("1.0", "1.2"), default="1.2",
                   help="OpenSCENARIO version (1.0: CARLA ScenarioRunner's; --to carla always writes 1.0)")
    p.add_argument("--hero", default=None, help="actor id that becomes CARLA's hero (default: the ego, else "
                                                "the first car of the first collision)")
    p.add_argument("--samples", default="0", help="also export the scene's first N joint samples as "
                                                  "variant-000/ ... (the scene must hold them: popup scene --samples)")
    p.set_defaults(run=_run_export)


def _run_export(args: argparse.Namespace) -> int:
    from .export import export_scene

    for name, path in export_scene(args.scene, args.out, [t.strip() for t in args.to.split(",") if t.strip()],
                                   force=args.force, usd_format=args.usd_format, osc_version=args.osc_version,
                                   hero=args.hero, samples=_count(args.samples)):
        print(f"{name}: {path}")
    return 0


def _add_replay(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="run a simulator on an export folder (e.g. out/export/sumo)")
    p.add_argument("export", type=Path)
    p.add_argument("--mode", default=None, help="sumo: 'traci' (moveToXY, default) or 'fcd-replay'")
    p.set_defaults(run=_run_replay)


def _run_replay(args: argparse.Namespace) -> int:
    from .export import replay_export

    for line in replay_export(args.export, mode=args.mode):
        print(line)
    return 0


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="the whole flow on the shipped sample scenes")
    p.add_argument("--out", type=Path, default=Path("out/demo"))
    p.add_argument("--scenes", default=None, help="comma list of sample scene names (default: all)")
    p.add_argument("--scenes-dir", type=Path, default=None,
                   help="folder holding the sample scenes (default: the ones installed with Popup)")
    p.set_defaults(run=_run_demo)


def _run_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    for line in run_demo(args.out, scenes=args.scenes.split(",") if args.scenes else None,
                         scenes_dir=args.scenes_dir):
        print(line)
    return 0


# --- overlay / verify (issue: verification) --------------------------------------

def _add_overlay(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("overlay", help="draw tracks, lines and truth back onto the source frames")
    p.add_argument("tracks", type=Path)
    p.add_argument("--annotations", type=Path, default=None, help="default: found beside the tracks")
    p.add_argument("--truth", type=Path, default=None, help="default: truth.json beside the annotations")
    p.add_argument("--interpolate", action="store_true", help="also draw the frames between annotated ones")
    p.add_argument("--scene", type=Path, default=None, help="scene for the bird's-eye plot (default: scene.json "
                   "beside the tracks, if any)")
    p.add_argument("--uncertainty", action="store_true", help="also draw 20 joint posterior samples' boxes "
                                                              "(pf tracks)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.set_defaults(run=_run_overlay)


def _run_overlay(args: argparse.Namespace) -> int:
    from .render.overlay import overlay_cli

    for line in overlay_cli(args.tracks, args.out, annotations=args.annotations, truth=args.truth,
                            interpolate=args.interpolate, scene=args.scene, force=args.force,
                            uncertainty=args.uncertainty):
        print(line)
    return 0


def _add_verify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("verify", help="read every export back, project it, compare with the tracks")
    p.add_argument("export", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--threshold", type=float, default=2.0, help="largest allowed discrepancy [px]")
    p.add_argument("--annotations", type=Path, default=None, help="source frames for the MuJoCo blend "
                   "(default: found through the scene's tracks)")
    p.add_argument("--force", action="store_true", help="replace an existing output folder")
    p.set_defaults(run=_run_verify)


def _run_verify(args: argparse.Namespace) -> int:
    from .verify import verify_cli

    ok, lines = verify_cli(args.export, args.out, threshold_px=args.threshold, annotations=args.annotations,
                           force=args.force)
    for line in lines:
        print(line)
    return 0 if ok else 1


# --- serve / job (issue: annotation web app) -------------------------------------

# --- calibrate (issue: real cameras) ---------------------------------------------

def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="checkerboard video or image folder -> camera file (intrinsics, lens)")
    p.add_argument("source", type=Path, help="a video of the checkerboard, or a folder of images")
    p.add_argument("--board", default="9x6", help="inner corners per row x per column (default 9x6)")
    p.add_argument("--square", type=float, default=0.025, help="square size [m]")
    p.add_argument("--model", choices=("opencv", "fisheye"), default="opencv", help="lens model")
    p.add_argument("--out", type=Path, required=True, help="camera file to write (popup.camera/1)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_calibrate)


def _run_calibrate(args: argparse.Namespace) -> int:
    from .calibration import calibrate_cli, summary

    cal = calibrate_cli(args.source, args.board, args.square, args.out, model=args.model, progress=not args.quiet)
    print(summary(cal))
    print(f"wrote {args.out}")
    return 0


def _add_egomotion(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("egomotion", help="dash-cam video (or frames folder) -> camera poses (pose CSV), no GPS")
    p.add_argument("source", type=Path, help="the video, or a folder of its frames")
    p.add_argument("--tracks", type=Path, default=None, help="tracks.json: the focal length, and vehicles to mask")
    p.add_argument("--camera", type=Path, default=None, help="camera file (popup calibrate): intrinsics and lens")
    p.add_argument("--camera-height", type=float, default=1.65, help="camera height above the road [m]")
    p.add_argument("--pitch", type=float, default=None, help="camera pitch [deg, down positive]; default estimated")
    p.add_argument("--roll", type=float, default=None, help="camera roll [deg]; default estimated")
    p.add_argument("--out", type=Path, required=True, help="pose CSV to write")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_run_egomotion)


def _run_egomotion(args: argparse.Namespace) -> int:
    from .egomotion import egomotion_cli, summary

    motion = egomotion_cli(args.source, args.tracks, args.out, camera_file=args.camera,
                           camera_height_m=args.camera_height, pitch_deg=args.pitch, roll_deg=args.roll,
                           progress=not args.quiet)
    print(summary(motion))
    print(f"wrote {args.out}")
    return 0


def _add_annotate(sub: argparse._SubParsersAction) -> None:
    from .annotate.cli import add_commands

    add_commands(sub)


COMMANDS = [_add_calibrate, _add_egomotion, _add_reconstruct, _add_simulate_crowd, _add_evaluate, _add_sample_scene,
            _add_scene, _add_export, _add_replay, _add_demo, _add_overlay, _add_verify, _add_annotate]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="popup", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for add in COMMANDS:
        add(sub)
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except InputError as exc:
        print(f"popup {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
