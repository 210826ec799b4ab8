"""The two outlier filters drop the planted bad work and keep the good."""

import numpy as np
from conftest import perfect_annotations

from popup.annotations import DimensionLine, Submission
from popup.filtering import filter_outliers


def five_workers(clip, jitter_px=0.5):
    """Five careful workers per frame who all drew the same edges, each within ~1 px."""
    base = perfect_annotations(clip, workers=2)
    rng = np.random.default_rng(3)
    subs = []
    for s in base.submissions:
        for k in range(5):
            lines = tuple(ln._replace(points=ln.points + rng.normal(0, jitter_px, (2, 2))) for ln in s.lines)
            subs.append(s._replace(worker=f"w{k}", crop=s.crop + rng.normal(0, 2.0, 4), lines=lines))
    return base._replace(submissions=tuple(subs))


def _plant(ann):
    """A wrong-vehicle set, a height line filed as length, a stray line; returns what should go."""
    frame = ann.video.frames[3].index
    subs = list(ann.submissions)
    here = [i for i, s in enumerate(subs) if s.frame == frame]
    good = subs[here[0]]
    # A set on another vehicle: its crop box sits 300 px to the left.
    shift = np.array([-300.0, 0.0])
    wrong = Submission("w-wrong", frame, good.target, good.crop + np.tile(shift, 2),
                       tuple(ln._replace(points=ln.points + shift) for ln in good.lines))
    # A height line drawn as a length line, and a stray short diagonal line, in two good sets.
    a, b = subs[here[1]], subs[here[2]]
    height = next(ln for ln in a.lines if ln.entry == 2)
    swapped = DimensionLine(0, height.points)
    c0 = b.crop[:2] + 5
    stray = DimensionLine(1, np.array([c0, c0 + [4.0, 4.0]]))
    subs[here[1]] = a._replace(lines=a.lines + (swapped,))
    subs[here[2]] = b._replace(lines=b.lines + (stray,))
    subs.append(wrong)
    planted_lines = {(a.worker, frame, len(a.lines)), (b.worker, frame, len(b.lines))}
    return ann._replace(submissions=tuple(subs)), {("w-wrong", frame)}, planted_lines


def test_planted_bad_sets_and_lines_are_dropped_and_nothing_else(clip_0000):
    ann, bad_sets, bad_lines = _plant(five_workers(clip_0000))
    clean, report = filter_outliers(ann)
    assert {(d.worker, d.frame) for d in report.dropped_sets} == bad_sets
    assert {(d.worker, d.frame, d.line) for d in report.dropped_lines} == bad_lines
    kept = sum(len(s.lines) for s in clean.submissions)
    assert kept == report.lines_total - report.lines_in_dropped_sets - len(bad_lines)
    doc = report.to_json()
    assert doc["counts"]["sets_dropped"] == 1 and doc["counts"]["lines_dropped_step2"] == 2
    assert {d["reason"].split()[0] for d in doc["dropped_lines"]} <= {"length", "angle"}


def test_perfect_work_loses_nothing(clip_0000):
    ann = five_workers(clip_0000)
    clean, report = filter_outliers(ann)
    assert report.dropped_sets == () and report.dropped_lines == ()
    assert clean == ann


def test_filters_need_enough_work_to_judge(clip_0000):
    # One good set and the wrong-vehicle set in a frame: no median box is meaningful, so nothing is judged.
    ann, _, _ = _plant(five_workers(clip_0000))
    frame = ann.video.frames[3].index
    few = ann._replace(submissions=tuple(s for s in ann.submissions
                                         if s.frame != frame or s.worker in ("w0", "w-wrong")))
    _, report = filter_outliers(few)
    assert report.dropped_sets == () and all(d.frame != frame for d in report.dropped_lines)


def test_crops_squeezed_to_the_image_edge_are_kept_and_a_far_one_still_dropped(clip_0000):
    # Crops clipped to zero width at the image's right edge (a vehicle leaving the frame) overlap the median
    # fully; one elsewhere is another vehicle.  Before, 0 / 0 gave NaN overlaps (kept by accident, warned).
    ann = five_workers(clip_0000)
    frame = ann.video.frames[0].index
    subs = list(ann.submissions)
    here = [i for i, s in enumerate(subs) if s.frame == frame]
    edge = float(ann.video.image_size[0])
    for i in here:
        subs[i] = subs[i]._replace(crop=np.array([edge, subs[i].crop[1], edge, subs[i].crop[3]]))
    far = subs[here[0]]
    subs[here[0]] = far._replace(crop=np.array([edge - 400.0, far.crop[1], edge - 300.0, far.crop[3]]))
    with np.errstate(all="raise"):
        _, report = filter_outliers(ann._replace(submissions=tuple(subs)))
    assert [(d.worker, d.frame) for d in report.dropped_sets] == [(far.worker, frame)]
