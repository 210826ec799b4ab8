"""A seeded crowd simulator: ground-truth tracks -> ``popup.annotations/1``.

It follows the paper's study protocol: frames sampled at 2 fps, 10 workers,
worker ``w`` annotating the sampled frames ``i`` with ``i % 2 == w % 2`` (so
5 annotation sets per frame).  Every set is a crop box and one or more
dimension lines per entry, drawn on the projected ground-truth cuboid
(camera 2, true focal length) and then corrupted by :class:`CrowdModel`:

* **shared perception error** -- in each frame, every projected corner of the
  target is displaced by a Gaussian offset (scale ``shared_px + shared_rel *``
  the box's pixel height) that all workers share: where a rounded car body
  "ends" is ambiguous in the same way for everyone, so this error survives
  the median-based filters;
* **worker skill** -- each worker has an error scale drawn from a log-normal
  (``skill_spread``); the endpoint error of a line is Student-t with
  ``tail_df`` degrees of freedom (heavy tails) and scale
  ``skill * (endpoint_px + endpoint_rel * edge length)`` per coordinate;
* **edge choice** -- a line lies on one of the entry's four parallel cuboid
  edges, a visible one (an edge of a camera-facing face) unless the worker
  picks a hidden one (``hidden_edge``); edges with an end outside the image
  cannot be drawn;
* **wrong vehicle** -- with probability ``wrong_vehicle`` the whole set is
  drawn on another labelled vehicle of the frame (a *distractor*);
* **sloppy crop** -- crop corners jitter by ``crop_rel`` of the box size, and
  with probability ``sloppy_crop`` the box is misplaced by about its own size;
* **self-filtering** ("I cannot draw") -- per entry with probability
  ``skip_base + skip_truncated * truncated + skip_occluded * occluded / 3
  + skip_short`` (the last when every drawable edge is shorter than
  ``short_px``), times the worker's own propensity; reasons follow the paper
  (about a third "occluded", the rest free text);
* **gross mistakes** -- a line of another entry's edge filed under this entry
  (``entry_swap``), a stray line anywhere in the crop (``stray_line``);
* **extra lines** -- a second line on another edge (``second_line``);
* the "closer end" answer is right with probability ``closer_end_correct``
  (Necker-cube ambiguity); entry times are log-normal seconds.

The annotations never contain the truth: ``camera.f`` is null and targets
carry only their dimensions.  All randomness comes from one seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..annotations import (
    Annotations,
    CameraSpec,
    DimensionLine,
    Frame,
    Skip,
    Submission,
    Target,
    Video,
)
from ..geometry import (
    EDGE_FACES,
    EDGES,
    ENTRIES,
    Dimensions,
    camera_from_ground_rotation,
    ground_cuboid_corners,
    ground_visible_faces,
    project_ground_cuboid,
    project_points,
)
from ..lens import Distortion, distort_points
from ..tracks import Tracks

KITTI_FPS = 10.0
"""Frame rate of KITTI tracking videos [Hz]."""

OTHER_REASONS = {"truncated": "the object runs off the given image", "short": "it's mostly back view",
                 "small": "Bad angle, low resolution"}
"""Free-text "Other" reasons, in the words of the paper's workers (Figure 9)."""


class Visibility(NamedTuple):
    """KITTI's visibility labels of a target in a frame: truncated in [0, 1], occluded 0-3."""

    truncated: float
    occluded: int


class Distractor(NamedTuple):
    """Another vehicle in a frame that a worker may annotate by mistake.

    ``state`` is ``(x, y, z, yaw)`` in the camera frame [m, rad].
    """

    state: NDArray[np.float64]
    dimensions: Dimensions


@dataclass(frozen=True)
class CrowdModel:
    """Parameters of the simulated crowd (probabilities, pixels, seconds); see the module docstring."""

    workers: int = 10
    endpoint_px: float = 0.3
    endpoint_rel: float = 0.005
    skill_spread: float = 0.5
    tail_df: float = 2.5
    shared_px: float = 2.3
    shared_rel: float = 0.075
    crop_rel: float = 0.04
    sloppy_crop: float = 0.045
    wrong_vehicle: float = 0.02
    hidden_edge: float = 0.02
    skip_base: float = 0.007
    skip_truncated: float = 0.05
    skip_occluded: float = 0.015
    skip_short: float = 0.15
    short_px: float = 8.0
    skip_propensity_spread: float = 0.6
    entry_swap: float = 0.012
    stray_line: float = 0.01
    second_line: float = 0.03
    closer_end_correct: float = 0.7
    seconds_median: float = 8.0
    self_filter: float | None = None
    """When set, exactly this fraction of all entries is self-filtered (hardest-weighted), replacing the
    natural rate."""

    @classmethod
    def perfect(cls) -> CrowdModel:
        """Zero-noise workers: every line exactly on a visible projected edge, no skips or mistakes."""
        return cls(endpoint_px=0.0, endpoint_rel=0.0, skill_spread=0.0, shared_px=0.0, shared_rel=0.0, crop_rel=0.0,
                   sloppy_crop=0.0,
                   wrong_vehicle=0.0, hidden_edge=0.0, skip_base=0.0, skip_truncated=0.0, skip_occluded=0.0,
                   skip_short=0.0, entry_swap=0.0, stray_line=0.0, second_line=0.0, closer_end_correct=1.0)

    @classmethod
    def paper(cls) -> CrowdModel:
        """The realistic model, calibrated to the paper's crowd statistics (see docs/EVALUATION.md)."""
        return cls()


class CrowdSimulation(NamedTuple):
    """The simulator's output: the annotations, plus the lines workers drew *after* pressing
    "I cannot draw" (the paper asked for them, to measure self-filtering; never given to an estimator)."""

    annotations: Annotations
    withheld: tuple[Submission, ...]


def _inside(points: NDArray, size: tuple[int, int]) -> NDArray[np.bool_]:
    """Whether points ``(..., 2)`` lie inside the image (all coordinates, last axis reduced)."""
    w, h = size
    return np.isfinite(points).all(-1) & (points[..., 0] >= 0) & (points[..., 0] <= w) & (points[..., 1] >= 0) \
        & (points[..., 1] <= h)


def _clip(points: NDArray, size: tuple[int, int]) -> NDArray[np.float64]:
    return np.clip(points, 0.0, np.array(size, dtype=float))


def _box(points: NDArray, size: tuple[int, int]) -> NDArray[np.float64]:
    """Bounding box ``[x0, y0, x1, y1]`` of the projected points that image (a corner a lens cannot image is
    NaN), clipped to the image [px]; the whole image when none does."""
    seen = points[np.isfinite(points).all(axis=-1)]
    if not len(seen):
        return np.array([0.0, 0.0, float(size[0]), float(size[1])])
    lo, hi = _clip(seen.min(axis=0), size), _clip(seen.max(axis=0), size)
    return np.concatenate([lo, hi])


class _Entry(NamedTuple):
    """One worker's work on one entry before the skip decision."""

    set_index: int
    entry: int
    lines: tuple[DimensionLine, ...]
    skip_p: float
    reason: str
    seconds: float


def simulate_crowd(truth: Tracks, image_size: tuple[int, int], *, model: CrowdModel, seed: int,
                   frame_images: dict[int, Path] | None = None,
                   visibility: dict[tuple[str, int], Visibility] | None = None,
                   distractors: dict[int, tuple[Distractor, ...]] | None = None,
                   fps: float = KITTI_FPS, video_id: str = "simulated",
                   attitude: tuple[float, float] | None = None, lens: Distortion | None = None) -> Annotations:
    """Simulated crowd annotations of every ``ok`` truth state (see :func:`simulate_crowd_detail`)."""
    return simulate_crowd_detail(truth, image_size, model=model, seed=seed, frame_images=frame_images,
                                 visibility=visibility, distractors=distractors, fps=fps,
                                 video_id=video_id, attitude=attitude, lens=lens).annotations


def simulate_crowd_detail(truth: Tracks, image_size: tuple[int, int], *, model: CrowdModel, seed: int,
                          frame_images: dict[int, Path] | None = None,
                          visibility: dict[tuple[str, int], Visibility] | None = None,
                          distractors: dict[int, tuple[Distractor, ...]] | None = None,
                          fps: float = KITTI_FPS, video_id: str = "simulated",
                          attitude: tuple[float, float] | None = None,
                          lens: Distortion | None = None) -> CrowdSimulation:
    """Simulate the study protocol on ``truth`` (camera frame, true ``truth.camera.f``).

    ``attitude`` is the camera's true ``(pitch, roll)`` [rad] over the ground the vehicles stand on
    (:mod:`popup.geometry`'s ground frame; default level); the annotations do not say it.  ``lens``
    is the camera's distortion: workers see the box corners through it and err in that image (their
    lines are straight between the distorted corners, as a person draws them), and the annotations
    say it (``camera.distortion``, with the true ``f`` it needs).

    ``image_size`` is ``(width, height)`` [px]; ``visibility`` maps ``(target,
    frame)`` to KITTI truncation/occlusion (default: fully visible);
    ``distractors`` maps a frame to the other vehicles in it; ``fps`` [Hz] is
    the video's frame rate (frame times are seconds from the first sampled frame).
    """
    draw_rng, skip_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    cam = truth.camera
    ground = None if attitude is None else camera_from_ground_rotation(*attitude)
    frames = np.unique(np.concatenate([t.frames for t in truth.tracks]))
    slot = {int(fr): i for i, fr in enumerate(frames)}
    workers = [f"w{k + 1:02d}" for k in range(model.workers)]
    skill = np.exp(model.skill_spread * draw_rng.standard_normal(model.workers))
    propensity = np.exp(model.skip_propensity_spread * draw_rng.standard_normal(model.workers)
                        - model.skip_propensity_spread ** 2 / 2)
    visibility = visibility or {}
    distractors = distractors or {}

    sets: list[tuple[str, int, str, NDArray]] = []
    entries: list[_Entry] = []
    for track in truth.tracks:
        for i in np.flatnonzero(track.ok):
            frame = int(track.frames[i])
            vis = visibility.get((track.target, frame), Visibility(0.0, 0))
            x, y, z, yaw = track.states[i, :4]
            true_corners = distort_points(
                project_ground_cuboid(x, y, z, yaw, track.dimensions, cam.f, cam.cx, cam.cy, ground), cam, lens)
            imaged = true_corners[np.isfinite(true_corners).all(axis=-1), 1]  # a lens images no corner behind it
            box_height = float(np.ptp(imaged)) if len(imaged) else 0.0
            shared = (model.shared_px + model.shared_rel * box_height) * draw_rng.standard_normal((8, 2))
            for k, worker in enumerate(workers):
                if slot[frame] % 2 != k % 2:
                    continue
                state, dims, offset = track.states[i, :4], track.dimensions, shared
                others = distractors.get(frame, ())
                if others and draw_rng.random() < model.wrong_vehicle:
                    other = others[draw_rng.integers(len(others))]
                    state, dims, offset = other.state, other.dimensions, np.zeros((8, 2))
                corners_cam = ground_cuboid_corners(state[0], state[1], state[2], state[3], dims, ground)
                corners = distort_points(project_points(corners_cam, cam.f, cam.cx, cam.cy), cam, lens)
                # (3, 4): the edges the worker sees.
                faces = np.asarray(ground_visible_faces(state[0], state[1], state[2], state[3], dims, ground))
                visible = np.asarray(faces[EDGE_FACES].any(-1))
                crop = _crop(corners, image_size, model, draw_rng)
                for entry in range(3):
                    entries.append(_draw_entry(len(sets), entry, corners, offset, corners_cam, visible, crop, vis,
                                               image_size, model, skill[k], propensity[k], draw_rng))
                sets.append((worker, frame, track.target, crop))

    skipped = _decide_skips(np.array([e.skip_p for e in entries]), model, skip_rng)
    submissions, withheld = [], []
    for s, (worker, frame, target, crop) in enumerate(sets):
        mine = [(e, skipped[j]) for j, e in enumerate(entries) if e.set_index == s]
        lines = tuple(ln for e, sk in mine if not sk for ln in e.lines)
        skips = tuple(Skip(e.entry, e.reason, 0.6 * e.seconds) for e, sk in mine if sk)
        submissions.append(Submission(worker, frame, target, crop, lines, skips))
        withheld.append(Submission(worker, frame, target, crop, tuple(ln for e, sk in mine if sk for ln in e.lines)))

    images = frame_images or {}
    video = Video(video_id, fps, (int(image_size[0]), int(image_size[1])),
                  tuple(Frame(int(fr), float((fr - frames[0]) / fps), images.get(int(fr))) for fr in frames))
    targets = tuple(Target(t.target, t.dimensions) for t in truth.tracks)
    camera = CameraSpec(None, cam.cx, cam.cy) if lens is None else CameraSpec(cam.f, cam.cx, cam.cy, distortion=lens)
    ann = Annotations(video, camera, targets, tuple(submissions))
    return CrowdSimulation(ann, tuple(withheld))


def _crop(corners: NDArray, size: tuple[int, int], model: CrowdModel, rng: np.random.Generator) -> NDArray:
    """The worker's crop box around projected corners ``(8, 2)`` [px]."""
    box = _box(corners, size)
    extent = np.tile(box[2:] - box[:2], 2)
    box = box + model.crop_rel * extent * rng.standard_t(model.tail_df, 4)
    if rng.random() < model.sloppy_crop:
        box = box + np.tile(rng.choice([-1.0, 1.0], 2) * rng.uniform(0.6, 1.2, 2), 2) * extent
    box = np.concatenate([_clip(np.minimum(box[:2], box[2:]), size), _clip(np.maximum(box[:2], box[2:]), size)])
    return box if np.all(box[2:] - box[:2] >= 2.0) else _box(corners, size)


def _draw_entry(set_index: int, entry: int, corners: NDArray, offset: NDArray, corners_cam: NDArray,
                visible: NDArray, crop: NDArray,
                vis: Visibility, size: tuple[int, int], model: CrowdModel, skill: float, propensity: float,
                rng: np.random.Generator) -> _Entry:
    """The lines one worker draws for one entry, and how likely they are to press "I cannot draw".

    ``corners`` are the projected true corners (which edges can be drawn), ``offset`` the
    frame's shared perception error of each corner [px]."""
    seconds = float(model.seconds_median * np.exp(0.4 * rng.standard_normal() + 0.5 * vis.occluded / 3))
    edges_px = corners[EDGES]  # (3, 4, 2, 2)
    drawable = np.asarray(_inside(edges_px, size).all(-1))  # (3, 4)
    if not drawable[entry].any():
        return _Entry(set_index, entry, (), 1.0, OTHER_REASONS["truncated"], seconds)
    lengths = np.linalg.norm(edges_px[..., 1, :] - edges_px[..., 0, :], axis=-1)

    def pick(e: int, exclude: int | None = None) -> int | None:
        weights = drawable[e] * np.where(visible[e], 1.0, model.hidden_edge)
        if weights.sum() == 0:
            weights = drawable[e].astype(float)
        if exclude is not None:
            weights[exclude] = 0.0
        return None if weights.sum() == 0 else int(rng.choice(4, p=weights / weights.sum()))

    def draw(e: int, edge: int) -> DimensionLine | None:
        ends = edges_px[e, edge] + offset[EDGES[e, edge]]
        scale = skill * (model.endpoint_px + model.endpoint_rel * lengths[e, edge])
        points = _clip(ends + scale * rng.standard_t(model.tail_df, (2, 2)), size)
        if np.hypot(*(points[1] - points[0])) < 1.0:
            return None
        closer = None
        if ENTRIES[e] != "height":
            depth = corners_cam[EDGES[e, edge], 2]
            closer = int(np.argmin(depth)) if rng.random() < model.closer_end_correct else int(np.argmax(depth))
        return DimensionLine(entry, points, closer, float(seconds * rng.uniform(0.3, 0.7)))

    drawn_entry = entry
    if rng.random() < model.entry_swap:
        drawn_entry = int(rng.choice([e for e in range(3) if e != entry and drawable[e].any()] or [entry]))
    first = pick(drawn_entry)
    assert first is not None  # the entry has a drawable edge (checked above, or swapped to one that has)
    drawn = [draw(drawn_entry, first)]
    if rng.random() < model.second_line:
        second = pick(entry, exclude=first if drawn_entry == entry else None)
        if second is not None:
            drawn.append(draw(entry, second))
    if rng.random() < model.stray_line:
        stray = rng.uniform(crop[:2], crop[2:], (2, 2))
        if np.hypot(*(stray[1] - stray[0])) >= 1.0:
            drawn.append(DimensionLine(entry, stray, None, float(seconds * 0.3)))
    lines = tuple(ln for ln in drawn if ln is not None)

    short = bool(np.all(lengths[entry][drawable[entry]] < model.short_px))
    p = (model.skip_base + model.skip_truncated * vis.truncated + model.skip_occluded * vis.occluded / 3
         + model.skip_short * short) * propensity
    if vis.occluded >= 1 and rng.random() < 0.5:
        reason = "occluded"
    else:
        reason = OTHER_REASONS["truncated" if vis.truncated > 0 else "short" if short else "small"]
    if not lines:
        p = 1.0
    return _Entry(set_index, entry, lines, float(min(p, 0.95 if lines else 1.0)), reason, seconds)


def _decide_skips(p: NDArray, model: CrowdModel, rng: np.random.Generator) -> NDArray[np.bool_]:
    """Which entries are self-filtered: Bernoulli(p), or the forced fraction weighted by p."""
    forced = p >= 1.0
    if model.self_filter is None:
        return forced | (rng.random(len(p)) < p)
    k = int(round(model.self_filter * len(p)))
    # Weighted sampling without replacement (Gumbel top-k); entries that cannot be drawn come first.
    keys = np.log(np.maximum(p, 1e-3) + 1e-3) + rng.gumbel(size=len(p)) + 1e6 * forced
    chosen = np.zeros(len(p), dtype=bool)
    chosen[np.argsort(-keys)[:k]] = True
    return chosen | forced
