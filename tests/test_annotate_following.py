"""Following a requester's box on kitti-0001's real frames (31 at 10 fps), against KITTI's 2D boxes.

Threshold: a followed box must overlap KITTI's box of the same car with IoU >= 0.5 (PASCAL VOC's
criterion for "the same object") and overlap it more than any other labelled car in that frame.
That is what the hint is for: telling the worker *which* car; the worker draws the tight box.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from popup.annotate.following import Box, clip_box, follow, iou, read_gray

ROOT = Path(__file__).parents[1]
FRAMES = ROOT / "scenes" / "kitti-0001" / "frames"
LABELS = ROOT / "tests" / "data" / "kitti_0001" / "label_02" / "0001.txt"
SAME_CAR_IOU = 0.5


@pytest.fixture(scope="module")
def kitti():
    frames = read_gray([str(FRAMES / f"{i:06d}.png") for i in range(31)])
    boxes: dict[int, dict[int, Box]] = defaultdict(dict)
    for line in LABELS.read_text().splitlines():
        r = line.split()
        if r[2] in ("Car", "Van"):
            boxes[int(r[1])][int(r[0])] = (float(r[6]), float(r[7]), float(r[8]), float(r[9]))
    return frames, boxes


def check(boxes, tid, followed) -> list[float]:
    """IoU with the target at every labelled frame; asserts the followed box is nearer the target than any other car."""
    out = []
    for k, truth in sorted(boxes[tid].items()):
        got = followed.boxes[k]
        assert got is not None, (tid, k)
        out.append(iou(got, truth))
        others = [iou(got, b[k]) for o, b in boxes.items() if o != tid and k in b]
        assert not others or max(others) < out[-1], (tid, k, out[-1], max(others))
    return out


@pytest.mark.parametrize("tid", [4, 5, 7, 9])
def test_one_box_is_followed_to_every_frame(kitti, tid):
    frames, boxes = kitti
    first = min(boxes[tid])
    followed = follow(frames, {first: boxes[tid][first]})
    ious = check(boxes, tid, followed)
    print(f"\nKITTI track {tid} from frame {first}: IoU min {min(ious):.2f}, mean {np.mean(ious):.2f}, "
          f"at 2 fps samples " + " ".join(f"{v:.2f}" for v in ious[::5]))
    assert min(ious) >= SAME_CAR_IOU
    assert followed.method[first] == "anchor"


def test_a_correction_pulls_a_drifting_box_back(kitti):
    """Track 6 is half hidden behind track 4 from frame 15 on: from one box the follower drifts onto the occluder;
    the requester's correction on the last frame fixes every frame between (blend of both directions)."""
    frames, boxes = kitti
    b = boxes[6]
    one = follow(frames, {0: b[0]})
    assert iou(one.boxes[30], b[30]) < SAME_CAR_IOU  # the failure the correction is for
    two = follow(frames, {0: b[0], 30: b[30]})
    ious = check(boxes, 6, two)
    print(f"\nKITTI track 6, anchors 0 and 30: IoU min {min(ious):.2f}, mean {np.mean(ious):.2f}")
    assert min(ious) >= SAME_CAR_IOU
    assert two.boxes[30] == pytest.approx(b[30]) and two.boxes[0] == pytest.approx(b[0])


def test_a_box_leaving_the_picture_ends_the_follow():
    """A synthetic pan: a textured block slides out at the right edge; frames after it has gone are None."""
    rng = np.random.default_rng(0)
    texture = (rng.random((40, 60)) * 255).astype(np.uint8)
    frames = []
    for k in range(12):
        img = np.full((120, 200), 90, np.uint8)
        x = 100 + 12 * k
        w = max(min(60, 200 - x), 0)
        img[40:80, x:x + w] = texture[:, :w]
        frames.append(img)
    f = follow(frames, {0: (100.0, 40.0, 160.0, 80.0)})
    assert f.boxes[3] is not None and abs(f.boxes[3][0] - 136) <= 2
    gone = [k for k, b in enumerate(f.boxes) if b is None]
    assert gone and gone == list(range(gone[0], 12))
    assert gone[0] == 8  # frame 7 has 16 of 60 px columns inside (27%), frame 8 only 4 (7%): below a quarter


def test_clip_box():
    assert clip_box((-10, 0, 30, 40), 100, 100) == (0, 0, 30, 40)
    assert clip_box((90, 0, 150, 40), 100, 100) is None  # a sixth inside
    with pytest.raises(ValueError, match="anchor"):
        follow([np.zeros((10, 10), np.uint8)], {})
