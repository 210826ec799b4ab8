"""The render-back check: read every export back, project it onto the source camera, compare.

:func:`verify_export` is the entry point behind ``popup verify``.  For each
exporter folder of an ``popup export`` output (``<export>/<name>/`` with its
``popup_export.json`` marker; exporters found through the ``popup.exporters``
entry points, never imported by name) it calls the exporter's own
``read_back`` (which reads the written files or runs the simulator: SUMO's
FCD from a SUMO run, the USD stage's time samples, the MuJoCo bodies after
``mj_forward``, the OpenSCENARIO polylines, the highway-env replay, the KITTI
labels) and, where there is one, ``camera_read_back`` for the camera the
export carries.  At every source-video frame the scene spans it puts each
actor's read-back box in front of that camera and projects its 8 corners;
the reference is the scene's own box (the scene in ``<export>/scene.json``,
which is what the exporters were given) through the scene's camera.  The
discrepancy of an actor in a frame is the largest corner distance [px].

Only actors whose whole box is at least :data:`MIN_DEPTH` in front of the
camera and whose projection meets the image are compared (the ego vehicle,
around the camera, never is).  An actor missing from a read-back in such a
frame is a failure.  A planar simulator (SUMO) plays every vehicle on its
road surface: when an exporter's read-back heights are all one constant
while the scene's vary, it is compared at the scene's heights and its largest
height difference [m] is reported beside it.

When the tracks the scene was built from can be found (``scene.source``),
the scene itself is checked against them at the annotated frames (row
``scene``; front and back are alike there, since the scene builder resolves
them).  The MuJoCo export is rendered offscreen through its own camera and
blended over the source frames (``mujoco/<frame>.png``), the scene's boxes
drawn on top as wireframes for comparison.

Outputs (one folder, built under a temporary name): ``discrepancy.csv``
(exporter, actor, frame, time, largest and mean corner distance [px]),
``per_frame.csv`` (per source frame, each exporter's largest discrepancy
[px]), ``summary.txt`` (the printed lines), ``mujoco/*.png`` and
``birdseye.png``.
"""

from __future__ import annotations

import csv
import io
import sys
import time
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from .annotations import Annotations, load_annotations
from .errors import InputError
from .export import MARKER, Exporter, folder_exporter
from .files import output_folder, write_text
from .geometry import Camera, Dimensions, box_corners_world, project_cuboid, project_points
from .scene import ActorPoses, CameraTrack, Scene, camera_at, load_scene, source_frames
from .tracks import Tracks, load_tracks

MIN_DEPTH = 0.5
"""A box with a corner nearer than this in front of the camera is not compared [m]."""
RENDER_ALPHA = 0.5
"""Weight of a simulator's render in the blend over the source frame."""
SCENE = "scene"
"""Row name of the scene-against-tracks check."""


class Discrepancy(NamedTuple):
    """One actor in one frame: largest and mean projected-corner distance [px] (inf: behind the camera)."""

    exporter: str
    actor: str
    frame: int
    time: float
    max_px: float
    mean_px: float


class ExporterCheck(NamedTuple):
    """What one exporter's read-back gave against the reference."""

    name: str
    rows: tuple[Discrepancy, ...]
    missing: tuple[tuple[str, int], ...]  # (actor, frame) compared but absent from the read-back
    error: str | None
    seconds: float
    height_gap_m: float | None = None  # set for a planar read-back
    extra: tuple[tuple[str, float], ...] = ()  # (actor, time [s]) in the read-back where the scene has it absent

    @property
    def worst(self) -> Discrepancy | None:
        return max(self.rows, key=lambda r: r.max_px) if self.rows else None

    def failures(self, threshold_px: float) -> list[str]:
        """One line per failed check, naming the exporter, the actor and the frame."""
        if self.error is not None:
            return [f"FAIL {self.name}: read-back failed: {self.error}"]
        out = [f"FAIL {self.name}: {r.actor} frame {r.frame} (t = {r.time:.2f} s) is off by {r.max_px:.2f} px "
               f"(threshold {threshold_px:g} px)" for r in self.rows if not r.max_px <= threshold_px]
        by_actor: dict[str, list[int]] = {}
        for actor, frame in self.missing:
            by_actor.setdefault(actor, []).append(frame)
        out += [f"FAIL {self.name}: {actor} missing from the read-back at frames {_ranges(frames)}"
                for actor, frames in by_actor.items()]
        times: dict[str, list[float]] = {}
        for actor, t in self.extra:
            times.setdefault(actor, []).append(t)
        out += [f"FAIL {self.name}: {actor} is in the read-back at {len(ts)} times the scene has it absent "
                f"({min(ts):.2f}-{max(ts):.2f} s)" for actor, ts in times.items()]
        return out


class Verification(NamedTuple):
    """The exporters' checks (which decide ``ok``) and the scene-against-tracks check (reported only)."""

    threshold_px: float
    frames: tuple[int, ...]
    checks: tuple[ExporterCheck, ...]
    scene_check: ExporterCheck | None
    notes: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not any(c.failures(self.threshold_px) for c in self.checks)

    def summary(self, limit: int = 20) -> list[str]:
        """Per exporter the worst discrepancy, then the failures (at most ``limit`` per exporter)."""
        out = [f"verified {len(self.checks)} exports against the scene at {len(self.frames)} source frames "
               f"{_ranges(list(self.frames))}, threshold {self.threshold_px:g} px"]
        sc = self.scene_check
        if sc is not None and sc.worst is not None:
            w = sc.worst
            word = "WARN" if w.max_px > self.threshold_px else "ok"
            out.append(f"{SCENE:>12}: {word} max {w.max_px:.3f} px ({w.actor}, frame {w.frame}) against its "
                       f"tracks, {len(sc.rows)} boxes at the annotated frames (reported, never failed: the scene "
                       "stands boxes upright on its ground, so a tilted camera shows here)")
        for c in self.checks:
            cw = c.worst
            if c.error is not None:
                out.append(f"{c.name:>12}: read-back failed ({c.seconds:.2f} s)")
                continue
            status = "ok" if not c.failures(self.threshold_px) else "FAIL"
            worst = f"max {cw.max_px:.3f} px ({cw.actor}, frame {cw.frame})" if cw else "nothing in view"
            planar = f"; planar, heights up to {c.height_gap_m:.2f} m off" if c.height_gap_m is not None else ""
            out.append(f"{c.name:>12}: {status} {worst}, {len(c.rows)} boxes compared ({c.seconds:.2f} s){planar}")
        for c in self.checks:
            fails = c.failures(self.threshold_px)
            out += fails[:limit] + ([f"... and {len(fails) - limit} more for {c.name}"] if len(fails) > limit else [])
        out += list(self.notes)
        out.append("verify: all exports agree with the scene" if self.ok else "verify: FAILED")
        return out


def _ranges(values: list[int]) -> str:
    """``[0, 1, 2, 5]`` as ``0-2, 5``."""
    values = sorted(set(values))
    parts, start = [], None
    for i, v in enumerate(values):
        start = v if start is None else start
        if i + 1 == len(values) or values[i + 1] != v + 1:
            parts.append(f"{start}" if start == v else f"{start}-{v}")
            start = None
    return ", ".join(parts)


# --- sampling poses and cameras at times --------------------------------------------------

def poses_at(times: NDArray, pose: NDArray, t: NDArray, max_gap: float) -> NDArray[np.float64]:
    """Poses ``(m, 4)`` at times ``t`` by linear interpolation (yaw unwrapped); NaN further than
    ``max_gap`` [s] from any sample or outside the samples' span."""
    order = np.argsort(times)
    times, pose = np.asarray(times, float)[order], np.asarray(pose, float)[order]
    out = np.full((len(t), 4), np.nan)
    if not len(times):
        return out
    pose = pose.copy()
    pose[:, 3] = np.unwrap(pose[:, 3])
    for j in range(4):
        out[:, j] = np.interp(t, times, pose[:, j])
    i = np.clip(np.searchsorted(times, t), 1, max(len(times) - 1, 1))
    gap = np.minimum(np.abs(t - times[i - 1]), np.abs(t - times[np.minimum(i, len(times) - 1)]))
    bad = (gap > max_gap) | (t < times[0] - max_gap) | (t > times[-1] + max_gap)
    out[bad] = np.nan
    return out


def project_boxes(pose: NDArray, dims: Dimensions, rotation: NDArray, centre: NDArray,
                  camera: Camera) -> NDArray[np.float64]:
    """Projected corners ``(m, 8, 2)`` [px] of world poses ``(m, 4)``; NaN where a corner is nearer than MIN_DEPTH."""
    corners = box_corners_world(pose, dims)  # (m, 8, 3)
    cam = np.einsum("mki,mij->mkj", corners - centre[:, None, :], rotation)  # R^T (p - C)
    px = project_points(cam, camera.f, camera.cx, camera.cy)
    px[~(cam[..., 2] >= MIN_DEPTH)] = np.nan
    return px


def _in_view(px: NDArray, camera: Camera) -> NDArray[np.bool_]:
    """Boxes ``(m, 8, 2)`` wholly in front of the camera whose projection meets the image."""
    finite = np.all(np.isfinite(px), axis=(1, 2))
    lo, hi = px.min(axis=1), px.max(axis=1)  # NaN where not finite: then no comparison holds
    meets = (hi[:, 0] >= 0) & (lo[:, 0] <= camera.width) & (hi[:, 1] >= 0) & (lo[:, 1] <= camera.height)
    return finite & meets


# --- the checks -----------------------------------------------------------------------------

class _Reference(NamedTuple):
    """The scene's boxes at the check frames: projected corners per actor and which are in view."""

    frames: NDArray[np.int64]
    times: NDArray[np.float64]
    pixels: dict[str, NDArray[np.float64]]  # actor -> (m, 8, 2)
    in_view: dict[str, NDArray[np.bool_]]


def reference(scene: Scene) -> _Reference:
    frames, times = source_frames(scene)
    rot, centre = camera_at(scene.camera, scene.times, times)
    pixels, view = {}, {}
    for a in scene.actors:
        pose = poses_at(scene.times[a.present], a.pose[a.present], times, 0.5 / scene.rate + 1e-6)
        pixels[a.id] = project_boxes(pose, a.dimensions, rot, centre, scene.camera.camera)
        view[a.id] = _in_view(pixels[a.id], scene.camera.camera)
    return _Reference(frames, times, pixels, view)


def compare(name: str, scene: Scene, ref: _Reference, poses: dict[str, ActorPoses],
            camera: CameraTrack | None, seconds: float) -> ExporterCheck:
    """One exporter's read-back poses (and camera, if it exports one) against the reference boxes."""
    camera = camera or scene.camera
    rot, centre = camera_at(camera, scene.times, ref.times)
    z_back = np.concatenate([p.pose[:, 2] for p in poses.values()]) if poses else np.zeros(0)
    z_scene = np.concatenate([a.pose[a.present, 2] for a in scene.actors])
    planar = len(z_back) > 0 and np.ptp(z_back) < 1e-6 and np.ptp(z_scene) > 1e-3
    rows, missing, height_gap = [], [], 0.0
    for a in scene.actors:
        view = ref.in_view[a.id]
        if not view.any():
            continue
        got = poses.get(a.id)
        pose = (poses_at(got.times, got.pose, ref.times, 0.5 / scene.rate + 1e-6) if got is not None
                else np.full((len(ref.times), 4), np.nan))
        if planar:
            scene_z = poses_at(scene.times[a.present], a.pose[a.present], ref.times, 0.5 / scene.rate + 1e-6)[:, 2]
            with np.errstate(invalid="ignore"):
                height_gap = max(height_gap, float(np.nanmax(np.abs(pose[view, 2] - scene_z[view]), initial=0.0)))
            pose[:, 2] = scene_z
        px = project_boxes(pose, a.dimensions, rot, centre, camera.camera)
        dist = np.linalg.norm(px - ref.pixels[a.id], axis=-1)  # (m, 8)
        for j in np.flatnonzero(view):
            if np.isnan(pose[j]).any():
                missing.append((a.id, int(ref.frames[j])))
                continue
            d = dist[j] if np.all(np.isfinite(dist[j])) else np.full(8, np.inf)
            rows.append(Discrepancy(name, a.id, int(ref.frames[j]), float(ref.times[j]), float(d.max()),
                                    float(d.mean())))
    return ExporterCheck(name, tuple(rows), tuple(missing), None, seconds, height_gap if planar else None,
                         absent_in_scene(scene, poses))


def absent_in_scene(scene: Scene, poses: dict[str, ActorPoses]) -> tuple[tuple[str, float], ...]:
    """(actor, time [s]) of every read-back pose more than half a step from any time the scene has the actor:
    a vehicle a player keeps driving after its track ends, or brings in before it appears."""
    out = []
    for a in scene.actors:
        got = poses.get(a.id)
        present = scene.times[a.present]
        if got is None or not len(got.times):
            continue
        if not len(present):
            out += [(a.id, float(t)) for t in got.times]
            continue
        k = np.clip(np.searchsorted(present, got.times), 1, len(present) - 1) if len(present) > 1 else np.zeros(
            len(got.times), dtype=int)
        gap = np.minimum(np.abs(got.times - present[k]), np.abs(got.times - present[np.maximum(k - 1, 0)]))
        out += [(a.id, float(t)) for t in got.times[gap > 0.5 / scene.rate + 1e-6]]
    return tuple(out)


def check_scene_against_tracks(scene: Scene, tracks: Tracks) -> ExporterCheck:
    """The scene's boxes at the tracks' ``ok`` frames against the tracks' own projections (front/back alike)."""
    start = time.perf_counter()
    by_id = {a.id: a for a in scene.actors}
    rows = []
    cam = tracks.camera
    for t in tracks.tracks:
        a = by_id.get(t.target)
        keep = t.ok & (t.times >= scene.times[0] - 1e-6) & (t.times <= scene.times[-1] + 1e-6)
        if a is None or not keep.any():
            continue
        s, times, frames = t.states[keep], t.times[keep], t.frames[keep]
        rot, centre = camera_at(scene.camera, scene.times, times)
        pose = poses_at(scene.times[a.present], a.pose[a.present], times, 0.5 / scene.rate + 1e-6)
        ours = project_boxes(pose, a.dimensions, rot, centre, scene.camera.camera)
        yaw = s[:, 3:4] + np.array([0.0, np.pi])  # (m, 2): as estimated, and turned end for end
        theirs = project_cuboid(s[:, :1], s[:, 1:2], s[:, 2:3], yaw, t.dimensions, s[:, 4:5], cam.cx, cam.cy)
        dist = np.linalg.norm(theirs - ours[:, None], axis=-1)  # (m, 2, 8)
        best = dist[np.arange(len(s)), np.argmin(dist.max(axis=-1), axis=1)]
        for j in np.flatnonzero(_in_view(ours, scene.camera.camera)):
            d = best[j] if np.all(np.isfinite(best[j])) else np.full(8, np.inf)
            rows.append(Discrepancy(SCENE, t.target, int(frames[j]), float(times[j]), float(d.max()),
                                    float(d.mean())))
    return ExporterCheck(SCENE, tuple(rows), (), None, time.perf_counter() - start)


def export_folders(export_dir: Path) -> list[tuple[str, Path, Exporter]]:
    """The exporter folders of an export output: (exporter name, folder, exporter), sorted by name."""
    found = [(e.name, marker.parent, e) for marker in sorted(export_dir.glob(f"*/{MARKER}"))
             for e in [folder_exporter(marker.parent)]]
    if not found:
        raise InputError(export_dir, "", f"no exporter folders (*/{MARKER}): expected the output of popup export")
    return found


def read_back(e: Exporter, folder: Path) -> tuple[dict[str, ActorPoses], CameraTrack | None]:
    """An exporter's own read-back of its folder, and its camera where it exports one."""
    return e.read_back(folder), (e.camera_read_back(folder) if e.camera_read_back is not None else None)


def find_tracks(scene: Scene, scene_path: Path) -> Path | None:
    """The tracks file named by ``scene.source['tracks']`` (as given, or beside the scene or its export)."""
    from .render.frames import resolve_path

    name = scene.source.get("tracks")
    return resolve_path(name, [scene_path.parent, scene_path.parent.parent]) if isinstance(name, str) else None


def verify_export(export_dir: Path, threshold_px: float = 2.0, progress: bool = True,
                  ) -> tuple[Verification, Scene, dict[str, Path]]:
    """Run every exporter's read-back in ``export_dir`` and compare it with the scene (and the scene with
    its tracks).  Returns the verification, the scene and the exporter folders by name."""
    export_dir = Path(export_dir)
    if not export_dir.is_dir():
        raise InputError(export_dir, "", "export folder not found")
    if not (threshold_px > 0 and np.isfinite(threshold_px)):
        raise InputError(None, "--threshold", f"expected a positive number of pixels, found {threshold_px}")
    scene_path = export_dir / "scene.json"
    scene = load_scene(scene_path)
    folders = export_folders(export_dir)
    ref = reference(scene)
    checks, notes, scene_check = [], [], None
    tracks_path = find_tracks(scene, scene_path)
    if tracks_path is not None:
        scene_check = check_scene_against_tracks(scene, load_tracks(tracks_path))
    else:
        named = scene.source.get("tracks")
        why = f"the scene's tracks ({named}) were not found" if named else "the scene names no tracks file"
        notes.append(f"note: {why}; the scene itself was not checked against tracks")
    for name, folder, module in tqdm(folders, desc="verify", unit="export", file=sys.stderr,
                                     disable=not progress, leave=False):
        start = time.perf_counter()
        try:
            poses, camera = read_back(module, folder)
            checks.append(compare(name, scene, ref, poses, camera, time.perf_counter() - start))
        except Exception as exc:  # any failure to read an export back is that exporter's failed check
            checks.append(ExporterCheck(name, (), (), f"{type(exc).__name__}: {exc}", time.perf_counter() - start))
    verification = Verification(threshold_px, tuple(int(f) for f in ref.frames), tuple(checks), scene_check,
                                tuple(notes))
    return verification, scene, {name: folder for name, folder, _ in folders}


def _csv(verification: Verification) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["exporter", "actor", "frame", "time_s", "max_px", "mean_px"])
    for c in verification.checks + ((verification.scene_check,) if verification.scene_check else ()):
        for r in c.rows:
            w.writerow([r.exporter, r.actor, r.frame, f"{r.time:.3f}", f"{r.max_px:.4f}", f"{r.mean_px:.4f}"])
        for actor, frame in c.missing:
            w.writerow([c.name, actor, frame, "", "missing", "missing"])
    return buf.getvalue()


def _per_frame_csv(verification: Verification) -> str:
    """One row per source frame: the largest discrepancy over the actors [px] in one column per exporter."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame"] + [c.name for c in verification.checks])
    worst: dict[tuple[str, int], float] = {}
    for c in verification.checks:
        for r in c.rows:
            worst[c.name, r.frame] = max(worst.get((c.name, r.frame), 0.0), r.max_px)
    for frame in verification.frames:
        w.writerow([frame] + [f"{worst[c.name, frame]:.4f}" if (c.name, frame) in worst else ""
                              for c in verification.checks])
    return buf.getvalue()


def render_blend(scene: Scene, e: Exporter, folder: Path, frames: NDArray, out: Path,
                 ann: Annotations | None) -> list[str]:
    """An exporter's offscreen render of ``frames`` through its exported camera, blended over the source frames
    (through the annotations' lens, when they have one: the render is warped onto the distorted frames and
    the wireframes drawn as the lens bends them)."""
    from .render.frames import frame_image, read_frame
    from .render.overlay import source_lens
    from .render.style import PNG_PARAMS, TRACK_COLOURS, draw_box, draw_text

    assert e.render_frames is not None
    start = time.perf_counter()
    images = e.render_frames(folder, frames)
    cam = scene.camera.camera
    lens = source_lens(ann, cam) if ann is not None else None
    warp = _lens_warp(cam, ann) if ann is not None and lens is not None else None
    ref = reference(scene)
    row_of = {int(f): j for j, f in enumerate(ref.frames)}
    out.mkdir()
    cars = [a for a in scene.actors if a.kind != "ego"]
    for frame, rgb in tqdm(images.items(), desc=f"{e.name} blend", unit="frame", file=sys.stderr, leave=False):
        source = read_frame(frame_image(ann, frame) if ann is not None else None, (cam.width, cam.height))
        bgr = np.ascontiguousarray(rgb[:, :, ::-1])
        if warp is not None:
            bgr = cv2.remap(bgr, warp[0], warp[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        img = cv2.addWeighted(bgr, RENDER_ALPHA, source, 1.0 - RENDER_ALPHA, 0.0)
        j = row_of.get(frame)
        for i, a in enumerate(cars):
            if j is not None and ref.in_view[a.id][j]:
                draw_box(img, ref.pixels[a.id][j], TRACK_COLOURS[i % len(TRACK_COLOURS)], 1, lens=lens)
        draw_text(img, f"frame {frame}: {e.label} through the exported camera, blended; "
                       "wireframes: the scene",
                  (8, 18), (255, 255, 255), 0.5)
        cv2.imwrite(str(out / f"{frame:06d}.png"), img, PNG_PARAMS)
    where = "the source frames" if ann is not None else "a grey canvas (source frames not found)"
    return [f"{e.name}: rendered {len(images)} frames over {where} in {time.perf_counter() - start:.1f} s "
            f"-> {out.name}/"]


def _lens_warp(cam: Camera, ann: Annotations) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """``cv2.remap`` maps taking a pinhole render to the source image seen through ``ann``'s lens: for each
    source pixel, where its ray lands in the pinhole image (OpenCV's maps index pixel centres at integers,
    Popup's pixels have their centres at +0.5, :mod:`popup.geometry`)."""
    from .lens import undistort_points

    f = cam.f if np.isfinite(cam.f) or ann.camera.f is None else ann.camera.f
    ideal = Camera(float(f), cam.cx, cam.cy, cam.width, cam.height)
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    centres = np.stack([u, v], axis=-1).reshape(-1, 2) + 0.5
    pinhole = undistort_points(centres, ideal, ann.camera.distortion).reshape(cam.height, cam.width, 2) - 0.5
    return pinhole[..., 0].astype(np.float32), pinhole[..., 1].astype(np.float32)


def source_annotations(scene: Scene, scene_path: Path, annotations: Path | None) -> Annotations | None:
    """The annotations whose frames the scene came from: as given, else found through the scene's tracks."""
    from .render.frames import find_annotations

    if annotations is None:
        tracks_path = find_tracks(scene, scene_path)
        annotations = (find_annotations(tracks_path, load_tracks(tracks_path), scene.source)
                       if tracks_path is not None else None)
    return load_annotations(annotations) if annotations is not None else None


def verify_cli(export_dir: Path, out: Path, threshold_px: float = 2.0, annotations: Path | None = None,
               force: bool = False) -> tuple[bool, list[str]]:
    """``popup verify``: verify, render MuJoCo over the video, write the report folder; (ok, summary lines)."""
    from .render.birdseye import plot_birdseye

    start = time.perf_counter()
    if Path(out).exists() and not force:
        raise InputError(out, "", "output folder exists (use --force to replace it)")
    verification, scene, folders = verify_export(Path(export_dir), threshold_px)
    ann = source_annotations(scene, Path(export_dir) / "scene.json", annotations)
    ok = verification.ok
    with output_folder(Path(out), force=force) as tmp:
        extra = []
        renderers = [(name, folder, e) for name, folder in folders.items()
                     for e in [folder_exporter(folder)] if e.render_frames is not None]
        for name, folder, e in renderers[:1]:
            try:
                extra = render_blend(scene, e, folder, np.array(verification.frames), tmp / name, ann)
            except InputError:
                raise
            except Exception as exc:  # no GL, a broken model: the picture is missing, so the check fails
                extra, ok = [f"FAIL {name}: offscreen render failed: {type(exc).__name__}: {exc}"], False
        plot_birdseye(scene, tmp / "birdseye.png")
        lines = verification.summary() + extra + [f"wrote {Path(out)} in {time.perf_counter() - start:.1f} s"]
        write_text(tmp / "discrepancy.csv", _csv(verification))
        write_text(tmp / "per_frame.csv", _per_frame_csv(verification))
        write_text(tmp / "summary.txt", "\n".join(lines) + "\n")
    return ok, lines
