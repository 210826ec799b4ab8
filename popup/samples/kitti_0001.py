"""The sample scene ``scenes/kitti-0001``: KITTI tracking 0001's frames 0-30, three parked and passing cars,
their truth and simulated crowd annotations (``popup sample-scene kitti-0001``)."""

from __future__ import annotations

import shutil
from pathlib import Path

from ..annotations import (
    save_annotations,
)
from ..errors import InputError
from ..files import write_text
from ..study.clips import SAMPLE_STEP, check_sequence, load_clip, simulate_clip
from ..study.crowd import CrowdModel
from ..study.front import add_front_answers
from ..tracks import save_tracks

SAMPLE_SEQUENCE, SAMPLE_TRACKS, SAMPLE_LAST_FRAME = "0001", [4, 5, 6], 30


def make_sample_scene(kitti_root: str | Path, out: str | Path, seed: int = 0) -> Path:
    """Build ``scenes/kitti-0001``: frames 0-30 of KITTI tracking 0001, calib, oxts rows,
    the truth of tracks 4, 5, 6 at every frame, and simulated annotations of the frames
    0, 5, ..., 30 (2 fps).  Returns the annotations path."""
    out = Path(out)
    seq, paths = check_sequence(kitti_root, SAMPLE_SEQUENCE)
    all_frames = list(range(SAMPLE_LAST_FRAME + 1))
    sampled = all_frames[::SAMPLE_STEP]
    (out / "frames").mkdir(parents=True, exist_ok=True)
    for fr in all_frames:
        src = paths.images / f"{fr:06d}.png"
        if not src.is_file():
            raise InputError(src, "", "sample-scene frame missing")
        shutil.copyfile(src, out / "frames" / src.name)
    shutil.copyfile(paths.calib, out / "calib.txt")
    oxts_rows = paths.oxts.read_text().splitlines()[: SAMPLE_LAST_FRAME + 1]
    write_text(out / "oxts.txt", "\n".join(oxts_rows) + "\n")
    truth = load_clip(kitti_root, seq, SAMPLE_TRACKS, all_frames).truth
    if truth is None:
        raise InputError(paths.labels, "", f"tracks {SAMPLE_TRACKS} not found")
    save_tracks(truth, out / "truth.json")
    clip = load_clip(kitti_root, seq, SAMPLE_TRACKS, sampled)
    clip = clip._replace(frame_images={fr: out / "frames" / f"{fr:06d}.png" for fr in sampled})
    sim = simulate_clip(clip, CrowdModel.paper(), seed)
    assert clip.truth is not None
    # The workers also answer which end of a length line is the front (the task asks since issue 11).
    save_annotations(add_front_answers(sim.annotations, clip.truth, seed), out / "annotations.json")
    return out / "annotations.json"
