"""Verification overlays: tracks, annotation lines and ground truth drawn back onto the source frames.

:func:`overlay` is the entry point behind ``popup overlay``.  It writes, into
one output folder (built under a temporary name, then moved into place):

``frames/<index>.png``
    One image per annotated frame (and, with ``interpolate``, per video frame
    between them): each track's projected box as a wireframe in its colour,
    the front face crossed, its id and ground distance [m] beside it; the
    annotation lines coloured by entry (length, width, height), the lines and
    sets the outlier filter dropped dashed grey; each worker's crop box; the
    ground-truth box in white where there is truth; a legend.
``contact_sheet.png``
    The annotated frames at half size, three to a row.
``overlay.mp4``
    All written frames as H.264 (yuv420p, even height) that plays in a browser.
``reprojection.csv``
    Per kept annotation line: the RMS endpoint distance [px] to the projected
    box edge it matches (:func:`popup.estimators.likelihood.line_residuals`: the best of
    the entry's four parallel edges, either orientation) and the length
    difference [px].
``birdseye.png``
    The scene's bird's-eye plot (:mod:`popup.render.birdseye`) when a scene is known.

With ``uncertainty`` (``popup overlay --uncertainty``, ``pf`` tracks with their posterior) every frame
also shows :data:`UNCERTAINTY_SAMPLES` joint posterior samples' boxes, thin and translucent in the
track's colour, under the mean box: the spread of what the lines allow.

Interpolated frames take each track's state from a monotone cubic (PCHIP)
through its ``ok`` states: position and focal length directly, yaw unwrapped
modulo pi (a box looks the same turned by pi, so an estimator's front/back
flip between frames does not spin the box in between).
"""

from __future__ import annotations

import csv
import io
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import PchipInterpolator
from tqdm import tqdm

from ..annotations import Annotations, load_annotations, undistorted
from ..errors import InputError
from ..estimators.likelihood import line_residuals
from ..files import output_folder, write_text
from ..filtering import FilterReport, filter_outliers
from ..geometry import ENTRIES, Camera, Dimensions, ground_cuboid_corners, project_points
from ..lens import distort_points
from ..scene import Scene, load_scene
from ..tracks import Track, Tracks, load_tracks
from .birdseye import plot_birdseye
from .frames import find_annotations, frame_image, read_frame
from .style import (
    DROPPED_COLOUR,
    ENTRY_COLOURS,
    FONT,
    LABEL_SCALE,
    PNG_PARAMS,
    SHIFT,
    TRACK_COLOURS,
    TRUTH_COLOUR,
    draw_box,
    draw_dashed,
    draw_text,
    fixed_point,
)

MIN_DEPTH = 0.1
"""A box with a corner nearer than this in front of the camera is not drawn [m]."""
LEGEND_WIDTH = 170
CROP_TICK = 8.0
"""Length of a crop box's corner ticks [px]."""
VIDEO_QUALITY = 7
"""imageio-ffmpeg quality 0-10; 7 is x264 CRF 15, which keeps 1 px lines sharp."""


class LineResidual(NamedTuple):
    """One kept annotation line against its matched projected edge [px]."""

    frame: int
    target: str
    worker: str
    entry: str
    line: int
    distance: float  # RMS endpoint distance
    length_diff: float


class OverlayResult(NamedTuple):
    folder: Path
    frames: tuple[int, ...]
    residuals: tuple[LineResidual, ...]
    seconds: float

    def summary(self) -> list[str]:
        """Per frame and target: median and worst line distance, then the totals."""
        out = []
        groups: dict[tuple[int, str], list[float]] = {}
        for r in self.residuals:
            groups.setdefault((r.frame, r.target), []).append(r.distance)
        for (frame, target), d in sorted(groups.items()):
            out.append(f"frame {frame:4d} {target}: {len(d)} lines, median {np.median(d):.1f} px, "
                       f"worst {np.max(d):.1f} px")
        if self.residuals:
            d = [r.distance for r in self.residuals]
            out.append(f"all frames: {len(d)} kept lines, median {np.median(d):.1f} px, worst {np.max(d):.1f} px")
        out.append(f"wrote {len(self.frames)} frames, contact sheet, video and reprojection.csv to {self.folder} "
                   f"in {self.seconds:.1f} s")
        return out


UNCERTAINTY_SAMPLES = 20
"""Joint samples whose boxes ``--uncertainty`` draws."""
UNCERTAINTY_ALPHA = 0.45
"""Opacity of the sampled boxes."""


def sample_tracks(tracks: Tracks, n: int, seed: int = 0) -> list[Tracks]:
    """``n`` joint posterior samples of ``tracks`` (:func:`popup.estimators.posterior.joint_samples`), each
    as tracks; a one-line error when the tracks carry no posterior."""
    from ..estimators.posterior import joint_samples

    if tracks.posterior is None:
        raise InputError(None, "--uncertainty", f"the tracks carry no posterior (method {tracks.method!r}; "
                                                "popup reconstruct --method pf keeps it)")
    js = joint_samples(tracks, n, seed)
    return [tracks._replace(tracks=tuple(t._replace(states=js.states[t.target][k]) for t in tracks.tracks
                                         if t.target in js.states)) for k in range(n)]


def states_at(track: Track, frames: NDArray) -> NDArray[np.float64]:
    """The track's states ``(m, 5)`` at video frame indices ``frames``; NaN outside its ``ok`` span.

    Exact at the track's own frames; PCHIP in between (yaw unwrapped modulo pi).
    """
    frames = np.asarray(frames, dtype=float)
    out = np.full((len(frames), 5), np.nan)
    ok = track.has_pose
    key_frames, key = track.frames[ok].astype(float), track.states[ok].copy()
    if len(key_frames) >= 2:
        key[:, 3] = np.unwrap(key[:, 3], period=np.pi)
        inside = (frames >= key_frames[0]) & (frames <= key_frames[-1])
        out[inside] = PchipInterpolator(key_frames, key, axis=0)(frames[inside])
    exact = np.isin(frames, track.frames)
    rows = np.searchsorted(track.frames, frames[exact].astype(np.int64))
    out[exact] = track.states[rows]
    return out


def projected_boxes(tracks: Tracks, frame: int) -> dict[str, NDArray[np.float64]]:
    """Projected corners ``(8, 2)`` [px] of each track's box at a frame (only boxes in front of the camera)."""
    out = {}
    for t in tracks.tracks:
        s = states_at(t, np.array([frame]))[0]
        corners = box_pixels(s, t.dimensions, tracks.camera, tracks.camera_from_ground)
        if corners is not None:
            out[t.target] = corners
    return out


def box_pixels(state: NDArray, dims: Dimensions, camera: Camera,
               ground: NDArray | None = None) -> NDArray[np.float64] | None:
    """Projected corners ``(8, 2)`` [px] of a state (x, y, z, yaw, f) of a box upright on the ground
    ``ground`` (camera-from-ground rotation; None: a level camera), or None if not drawable."""
    if not np.all(np.isfinite(state)):
        return None
    x, y, z, yaw, f = state
    corners = ground_cuboid_corners(x, y, z, yaw, dims, ground)
    if corners[:, 2].min() < MIN_DEPTH:
        return None
    return project_points(corners, f, camera.cx, camera.cy)


def draw_legend(img: NDArray, has_truth: bool) -> None:
    """A small legend in the top-right corner."""
    items = [("track, front face crossed", TRACK_COLOURS[0], False)]
    if has_truth:
        items.append(("ground truth", TRUTH_COLOUR, False))
    items += [(f"{name} line", c, False) for name, c in zip(ENTRIES, ENTRY_COLOURS)]
    items.append(("dropped by filter", DROPPED_COLOUR, True))
    w, h = LEGEND_WIDTH, 14 * len(items) + 8
    x0 = img.shape[1] - w - 6
    roi = img[6:6 + h, x0:x0 + w]
    roi[:] = (roi * 0.45).astype(np.uint8)
    for i, (label, colour, dashed) in enumerate(items):
        y = 6 + 12 + 14 * i
        if dashed:
            draw_dashed(img, np.array([x0 + 6, y - 4]), np.array([x0 + 30, y - 4]), colour, 4, 3)
        else:
            cv2.line(img, (x0 + 6, y - 4), (x0 + 30, y - 4), colour, 2, cv2.LINE_AA)
        cv2.putText(img, label, (x0 + 36, y), FONT, 0.38, (255, 255, 255), 1, cv2.LINE_AA)


class _Drops(NamedTuple):
    sets: frozenset[tuple[int, str, str]]
    lines: frozenset[tuple[int, str, str, int]]


def _drops(report: FilterReport) -> _Drops:
    return _Drops(frozenset((d.frame, d.target, d.worker) for d in report.dropped_sets),
                  frozenset((d.frame, d.target, d.worker, d.line) for d in report.dropped_lines))


def draw_crop(img: NDArray, crop: NDArray, colour: tuple[int, int, int], dashed: bool) -> None:
    """A worker's crop box: corner ticks in the target's colour, or a dashed grey outline when dropped."""
    x0, y0, x1, y1 = crop
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], float)
    if dashed:
        for a, b in zip(corners, np.roll(corners, -1, axis=0)):
            draw_dashed(img, a, b, DROPPED_COLOUR)
        return
    tick = min(CROP_TICK, 0.3 * (x1 - x0), 0.3 * (y1 - y0))
    for c, towards in zip(corners, (corners[[1, 3]], corners[[0, 2]], corners[[3, 1]], corners[[2, 0]])):
        for t in towards:
            d = t - c
            cv2.line(img, fixed_point(c), fixed_point(c + tick * d / max(np.hypot(*d), 1e-9)), colour, 1,
                     cv2.LINE_AA, SHIFT)


def _place_label(taken: list[tuple[int, int, int, int]], x: int, y: int, w: int, h: int,
                 shape: tuple[int, ...]) -> tuple[int, int]:
    """A text origin near (x, y) whose box does not overlap the boxes in ``taken`` (moved up, then down)."""
    x = int(np.clip(x, 2, shape[1] - w - 2))
    for dy in (0, -h - 3, -2 * h - 6, h + 3, 2 * h + 6, -3 * h - 9):
        yy = int(np.clip(y + dy, h + 2, shape[0] - 3))
        box = (x, yy - h, x + w, yy + 3)
        if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for b in taken):
            taken.append(box)
            return x, yy
    taken.append((x, y - h, x + w, y + 3))
    return x, y


def draw_frame(img: NDArray, frame: int, time_s: float, tracks: Tracks, ann: Annotations, drops: _Drops,
               truth: Tracks | None, colours: dict[str, tuple[int, int, int]],
               residuals: list[LineResidual], samples: list[Tracks] | None = None) -> NDArray[np.uint8]:
    """One overlay image (drawn on a copy of ``img``): crops, truth, sampled boxes, boxes, then the lines."""
    img = img.copy()
    subs = [s for s in ann.submissions if s.frame == frame]
    for s in subs:
        if s.crop is not None:
            draw_crop(img, s.crop, colours.get(s.target, DROPPED_COLOUR), (s.frame, s.target, s.worker) in drops.sets)
    lens = source_lens(ann, tracks.camera)
    if truth is not None:
        for true_corners in projected_boxes(truth, frame).values():
            draw_box(img, true_corners, TRUTH_COLOUR, 1, front=False, lens=lens)
    if samples:
        layer = img.copy()
        for sampled in samples:
            for t in sampled.tracks:
                corners = box_pixels(states_at(t, np.array([frame]))[0], t.dimensions, tracks.camera,
                                     tracks.camera_from_ground)
                if corners is not None:
                    draw_box(layer, corners, colours[t.target], 1, front=False, lens=lens)
        img = np.asarray(cv2.addWeighted(layer, UNCERTAINTY_ALPHA, img, 1 - UNCERTAINTY_ALPHA, 0), dtype=np.uint8)
    labels = []
    for t in tracks.tracks:
        s = states_at(t, np.array([frame]))[0]
        corners = box_pixels(s, t.dimensions, tracks.camera, tracks.camera_from_ground)
        if corners is None:
            continue
        draw_box(img, corners, colours[t.target], lens=lens)
        labels.append((f"{t.target} {np.hypot(s[0], s[2]):.1f} m", corners if lens is None else lens(corners),
                       colours[t.target]))
    for s in subs:
        set_dropped = (s.frame, s.target, s.worker) in drops.sets
        for k, ln in enumerate(s.lines):
            if set_dropped or (s.frame, s.target, s.worker, k) in drops.lines:
                draw_dashed(img, ln.points[0], ln.points[1], DROPPED_COLOUR)
            else:
                cv2.line(img, fixed_point(ln.points[0]), fixed_point(ln.points[1]), ENTRY_COLOURS[ln.entry], 1,
                         cv2.LINE_AA, SHIFT)
    taken = [(0, 0, 620, 24), (img.shape[1] - LEGEND_WIDTH - 8, 0, img.shape[1], 120)]
    for text, corners, colour in sorted(labels, key=lambda item: item[1][:, 1].min()):
        (w, h), _ = cv2.getTextSize(text, FONT, LABEL_SCALE, 1)
        org = _place_label(taken, int(corners[:, 0].min()), int(corners[:, 1].min()) - 5, w, h, img.shape)
        draw_text(img, text, org, colour)
    d = [r.distance for r in residuals if r.frame == frame]
    stats = f"   lines: median {np.median(d):.1f} px, worst {np.max(d):.1f} px" if d else ""
    draw_text(img, f"frame {frame}  t = {time_s:.2f} s  f = {tracks.camera.f:.0f} px{stats}", (8, 18),
              (255, 255, 255), 0.5)
    draw_legend(img, truth is not None)
    return img


# --- reprojection -----------------------------------------------------------------------

def source_lens(ann: Annotations, camera: Camera) -> Callable[[NDArray], NDArray] | None:
    """Ideal pinhole pixels to the source image's through the annotations' lens (None: no lens)."""
    lens = ann.camera.distortion
    if lens is None:
        return None
    f = camera.f if np.isfinite(camera.f) or ann.camera.f is None else ann.camera.f
    ideal = Camera(float(f), camera.cx, camera.cy, *ann.video.image_size)
    return lambda px: distort_points(px, ideal, lens)


def reprojection(tracks: Tracks, ann: Annotations, drops: _Drops) -> list[LineResidual]:
    """Each kept annotation line against the projected box of its target's state in that frame
    (through the lens: the lines are undistorted as the estimators saw them)."""
    ann = undistorted(ann._replace(camera=ann.camera._replace(f=tracks.camera.f))) \
        if ann.camera.distortion is not None else ann
    by_target = tracks.by_target()
    out = []
    for s in ann.submissions:
        t = by_target.get(s.target)
        if t is None or (s.frame, s.target, s.worker) in drops.sets or not s.lines:
            continue
        keep = [k for k in range(len(s.lines)) if (s.frame, s.target, s.worker, k) not in drops.lines]
        state = states_at(t, np.array([s.frame]))[0]
        if not keep or not np.all(np.isfinite(state)):
            continue
        points = np.array([s.lines[k].points for k in keep])
        entries = np.array([s.lines[k].entry for k in keep])
        x, y, z, yaw, f = (state[i:i + 1] for i in range(5))
        r2, dlen = line_residuals(x, y, z, yaw, f, t.dimensions, tracks.camera.cx, tracks.camera.cy, points, entries)
        assert dlen is not None
        for j, k in enumerate(keep):
            out.append(LineResidual(s.frame, s.target, s.worker, ENTRIES[entries[j]], k,
                                    float(np.sqrt(0.5 * r2[0, j])), float(dlen[0, j])))
    return sorted(out, key=lambda r: (r.frame, r.target, r.worker, r.line))


def _csv(residuals: list[LineResidual], times: dict[int, float]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["frame", "time_s", "target", "worker", "entry", "line", "distance_px", "length_diff_px"])
    for r in residuals:
        w.writerow([r.frame, f"{times[r.frame]:.3f}", r.target, r.worker, r.entry, r.line, f"{r.distance:.2f}",
                    f"{r.length_diff:.2f}"])
    return buf.getvalue()


# --- outputs ----------------------------------------------------------------------------

def contact_sheet(images: list[NDArray], columns: int = 3, scale: float = 0.5) -> NDArray[np.uint8]:
    """Images tiled ``columns`` to a row at ``scale``, on black."""
    small = [cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) for im in images]
    h, w = small[0].shape[:2]
    rows = -(-len(small) // columns)
    sheet = np.zeros((rows * h, min(columns, len(small)) * w, 3), np.uint8)
    for i, im in enumerate(small):
        r, c = divmod(i, columns)
        sheet[r * h:(r + 1) * h, c * w:(c + 1) * w] = im[:h, :w]
    return sheet


def write_video(path: Path, images: Iterable[NDArray], size: tuple[int, int], fps: float) -> None:
    """H.264 MP4 (yuv420p, faststart) of BGR images of ``size`` (W, H); odd sizes are padded with black.

    ffmpeg encodes in its own process while ``images`` is still being produced.
    """
    try:
        import imageio_ffmpeg
    except ImportError:
        raise InputError(None, "overlay.mp4", "writing the overlay video needs imageio-ffmpeg: "
                                              "pip install 'popup[video]'") from None
    w, h = size
    pad_w, pad_h = w % 2, h % 2
    writer = imageio_ffmpeg.write_frames(str(path), (w + pad_w, h + pad_h), fps=fps, codec="libx264",
                                         pix_fmt_out="yuv420p", macro_block_size=2, quality=VIDEO_QUALITY,
                                         ffmpeg_log_level="error",
                                         output_params=["-preset", "veryfast", "-movflags", "+faststart"])
    writer.send(None)
    try:
        for im in images:
            padded = cv2.copyMakeBorder(im, 0, pad_h, 0, pad_w, cv2.BORDER_CONSTANT)
            writer.send(np.ascontiguousarray(padded[:, :, ::-1]))
    finally:
        writer.close()


def overlay(tracks: Tracks, ann: Annotations, out: Path, *, truth: Tracks | None = None, interpolate: bool = False,
            scene: Scene | None = None, force: bool = False, progress: bool = True,
            uncertainty: int = 0) -> OverlayResult:
    """Write the overlay folder ``out`` (see the module docstring); ``uncertainty`` joint samples' boxes too."""
    start = time.perf_counter()
    samples = sample_tracks(tracks, uncertainty) if uncertainty else None
    known = {t.id for t in ann.targets}
    colours = {t.target: TRACK_COLOURS[i % len(TRACK_COLOURS)] for i, t in enumerate(tracks.tracks)}
    for target in known - colours.keys():
        colours[target] = DROPPED_COLOUR
    _, report = filter_outliers(ann)
    drops = _drops(report)
    residuals = reprojection(tracks, ann, drops)
    annotated = sorted(fr.index for fr in ann.video.frames)
    frames = list(range(annotated[0], annotated[-1] + 1)) if interpolate else annotated
    times = np.interp(frames, annotated, [ann.frame_by_index()[i].time for i in annotated])
    time_of = dict(zip(frames, map(float, times)))
    size = ann.video.image_size
    span = times[-1] - times[0]
    fps = ann.video.fps if interpolate or span <= 0 else (len(annotated) - 1) / span
    sheet: dict[int, NDArray] = {}

    def drawn(folder: Path) -> Iterator[NDArray]:
        for frame in tqdm(frames, desc="overlay", unit="frame", file=sys.stderr, disable=not progress, leave=False):
            img = draw_frame(read_frame(frame_image(ann, frame), size), frame, time_of[frame], tracks, ann, drops,
                             truth, colours, residuals, samples)
            cv2.imwrite(str(folder / f"{frame:06d}.png"), img, PNG_PARAMS)
            if frame in annotated:
                sheet[frame] = img
            yield img

    with output_folder(out, force=force) as tmp:
        (tmp / "frames").mkdir()
        write_video(tmp / "overlay.mp4", drawn(tmp / "frames"), size, fps)
        cv2.imwrite(str(tmp / "contact_sheet.png"), contact_sheet([sheet[i] for i in annotated]),
                    PNG_PARAMS)
        write_text(tmp / "reprojection.csv", _csv(residuals, time_of))
        if scene is not None:
            plot_birdseye(scene, tmp / "birdseye.png")
    return OverlayResult(Path(out), tuple(frames), tuple(residuals), time.perf_counter() - start)


def overlay_cli(tracks_path: Path, out: Path, annotations: Path | None = None, truth: Path | None = None,
                interpolate: bool = False, scene: Path | None = None, force: bool = False,
                uncertainty: bool = False) -> list[str]:
    """``popup overlay``: find the annotations, truth and scene, draw, and return the summary lines."""
    tracks_path = Path(tracks_path)
    tracks = load_tracks(tracks_path)
    if annotations is None:
        annotations = find_annotations(tracks_path, tracks)
        if annotations is None:
            raise InputError(tracks_path, "", "cannot find the annotations: none beside the tracks file, "
                             "none named by the tracks or a scene; pass --annotations")
    ann = load_annotations(annotations)
    if not ann.video.frames:
        raise InputError(annotations, "video.frames", "expected at least one frame")
    missing = sorted({t.target for t in tracks.tracks} - {t.id for t in ann.targets})
    if missing:
        raise InputError(tracks_path, "tracks", f"targets not in {annotations}: {', '.join(missing)}")
    if truth is None and (Path(annotations).parent / "truth.json").exists():
        truth = Path(annotations).parent / "truth.json"
    truth_tracks = load_tracks(truth, family="popup.truth") if truth is not None else None
    if scene is None and (tracks_path.parent / "scene.json").exists():
        scene = tracks_path.parent / "scene.json"
    the_scene = load_scene(scene) if scene is not None else None
    if uncertainty:
        sample_tracks(tracks, 1)  # no posterior: refused before anything is drawn
    result = overlay(tracks, ann, Path(out), truth=truth_tracks, interpolate=interpolate, scene=the_scene,
                     force=force, uncertainty=UNCERTAINTY_SAMPLES if uncertainty else 0)
    return result.summary()
