"""Overlays on the real KITTI 0001 sample: pixels where the geometry says, the video, the report, bad input.

The tracks drawn are the sample's ground truth moved 0.8 m to the camera's
right (so the estimate and the truth boxes are apart and both can be
checked); the truth sidecar is found beside the annotations.
"""

from __future__ import annotations

import csv
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from popup.annotations import load_annotations, save_annotations
from popup.cli import main
from popup.errors import InputError
from popup.filtering import filter_outliers
from popup.geometry import EDGES, Dimensions, orientation_error, project_cuboid
from popup.render.overlay import overlay, overlay_cli, states_at
from popup.render.style import DROPPED_COLOUR, ENTRY_COLOURS, TRACK_COLOURS, TRUTH_COLOUR
from popup.tracks import Track, load_tracks, save_tracks

SAMPLE = Path(__file__).resolve().parents[1] / "scenes" / "kitti-0001"
SHIFT_X = 0.8  # [m]
W, H = 1242, 375


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    """The shifted-truth tracks file (beside a copy of the annotations) and the overlay folder drawn from it."""
    root = tmp_path_factory.mktemp("overlay")
    truth = load_tracks(SAMPLE / "truth.json", family="popup.truth")
    moved = tuple(t._replace(states=t.states + [SHIFT_X, 0, 0, 0, 0]) for t in truth.tracks)
    tracks = truth._replace(tracks=moved, format="popup.tracks/1", method="test")
    save_tracks(tracks, root / "tracks.json")
    out = root / "overlay"
    lines = overlay_cli(root / "tracks.json", out, annotations=SAMPLE / "annotations.json", interpolate=True)
    return root, tracks, truth, out, lines


def _near_colour(img: np.ndarray, pts: np.ndarray, colour, tol: int = 40) -> np.ndarray:
    """For each point (x, y) [px], whether a pixel of its 3x3 neighbourhood is within ``tol`` of ``colour``."""
    hits = []
    for x, y in pts:
        i, j = int(np.floor(y)), int(np.floor(x))
        patch = img[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2].astype(int)
        hits.append(bool(patch.size) and np.abs(patch - np.array(colour)).max(axis=-1).min() <= tol)
    return np.array(hits)


def _edge_samples(corners: np.ndarray) -> np.ndarray:
    """Points at tenths of each of the box's 12 projected edges, inside the image."""
    a, b = corners[EDGES.reshape(-1, 2)[:, 0]], corners[EDGES.reshape(-1, 2)[:, 1]]
    pts = np.concatenate([a + w * (b - a) for w in np.arange(1, 10) / 10])
    return pts[(pts[:, 0] > 2) & (pts[:, 0] < W - 2) & (pts[:, 1] > 2) & (pts[:, 1] < H - 2)]


def _segments(corners: np.ndarray) -> np.ndarray:
    """The 12 edges of projected corners as segments ``(12, 2, 2)``."""
    return corners[EDGES.reshape(-1, 2)]


def _far_from(pts: np.ndarray, segments: np.ndarray, margin: float = 4.0) -> np.ndarray:
    """Which points are further than ``margin`` [px] from every segment ``(k, 2, 2)``."""
    if not len(segments):
        return np.ones(len(pts), bool)
    a, b = segments[None, :, 0], segments[None, :, 1]
    d = b - a
    u = np.clip(np.sum((pts[:, None] - a) * d, -1) / np.maximum(np.sum(d * d, -1), 1e-9), 0, 1)
    return np.linalg.norm(pts[:, None] - (a + u[..., None] * d), axis=-1).min(axis=1) > margin


def test_boxes_are_drawn_where_the_geometry_puts_them(sample):
    root, tracks, truth, out, _ = sample
    cam, tcam = tracks.camera, truth.camera
    ann = load_annotations(SAMPLE / "annotations.json")
    truth_hits = []
    for frame in (0, 12, 30):  # annotated, interpolated, annotated
        img = cv2.imread(str(out / "frames" / f"{frame:06d}.png"))
        raw = cv2.imread(str(SAMPLE / "frames" / f"{frame:06d}.png"))
        boxes = []
        for t in tracks.tracks:
            x, y, z, yaw, f = t.states[list(t.frames).index(frame)]
            boxes.append(project_cuboid(x, y, z, yaw, t.dimensions, f, cam.cx, cam.cy))
        lines = np.array([ln.points for s in ann.submissions if s.frame == frame for ln in s.lines]).reshape(-1, 2, 2)
        for i, t in enumerate(tracks.tracks):
            # Later boxes and the annotation lines are drawn on top: sample away from them.
            on_top = np.concatenate([lines] + [_segments(b) for b in boxes[i + 1:]])
            pts = _edge_samples(boxes[i])
            pts = pts[_far_from(pts, on_top)]
            assert len(pts) >= 10, (frame, t.target)
            drawn = _near_colour(img, pts, TRACK_COLOURS[i]).mean()
            before = _near_colour(raw, pts, TRACK_COLOURS[i]).mean()
            assert drawn >= 0.85, (frame, t.target, drawn)
            assert before <= 0.3, (frame, t.target, before)
        on_top = np.concatenate([lines] + [_segments(b) for b in boxes])
        for t in truth.tracks:
            x, y, z, yaw, f = t.states[list(t.frames).index(frame)]
            pts = _edge_samples(project_cuboid(x, y, z, yaw, t.dimensions, f, tcam.cx, tcam.cy))
            truth_hits += list(_near_colour(img, pts[_far_from(pts, on_top)], TRUTH_COLOUR, 60))
    assert len(truth_hits) >= 30
    assert np.mean(truth_hits) >= 0.85


def test_lines_are_coloured_by_entry_and_dropped_lines_dashed_grey(sample):
    _, _, _, out, _ = sample
    ann = load_annotations(SAMPLE / "annotations.json")
    _, report = filter_outliers(ann)
    dropped_sets = {(d.frame, d.target, d.worker) for d in report.dropped_sets}
    dropped = {(d.frame, d.target, d.worker, d.line) for d in report.dropped_lines}
    assert dropped or dropped_sets, "the sample should have lines the filter drops"
    kept_hits, grey_hits = [], []
    for s in ann.submissions:
        img = cv2.imread(str(out / "frames" / f"{s.frame:06d}.png"))
        for k, ln in enumerate(s.lines):
            p, q = ln.points
            if (s.frame, s.target, s.worker) in dropped_sets or (s.frame, s.target, s.worker, k) in dropped:
                # 3 px along the line is inside the first 6 px dash.
                grey_hits.append(_near_colour(img, [p + 3.0 * (q - p) / np.linalg.norm(q - p)], DROPPED_COLOUR,
                                              50)[0])
            else:
                kept_hits.append(_near_colour(img, [(p + q) / 2], ENTRY_COLOURS[ln.entry], 90)[0])
    assert np.mean(kept_hits) >= 0.85
    assert np.mean(grey_hits) >= 0.7


def test_outputs_video_sheet_and_reprojection(sample):
    root, tracks, _, out, lines = sample
    frames = sorted(p.name for p in (out / "frames").glob("*.png"))
    assert frames == [f"{i:06d}.png" for i in range(31)]
    sheet = cv2.imread(str(out / "contact_sheet.png"))
    assert sheet.shape == (3 * 188, 3 * 621, 3)  # 7 annotated frames at half size, three to a row
    assert (out / "birdseye.png").exists() is False  # no scene beside these tracks

    cap = cv2.VideoCapture(str(out / "overlay.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 31
    assert (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))) == (W, H + 1)
    decoded = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        decoded.append(img)
    cap.release()
    assert len(decoded) == 31
    first = cv2.imread(str(out / "frames" / "000000.png"))
    assert cv2.PSNR(decoded[0][:H], first) > 28.0  # H.264 of the same picture

    ann = load_annotations(SAMPLE / "annotations.json")
    _, report = filter_outliers(ann)
    kept = sum(len(s.lines) for s in filter_outliers(ann)[0].submissions)
    with open(out / "reprojection.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == kept

    # One line by hand: RMS endpoint distance to the best of its entry's four edges, either way round.
    row = rows[0]
    sub = next(s for s in ann.submissions if s.frame == int(row["frame"]) and s.target == row["target"]
               and s.worker == row["worker"])
    ln = sub.lines[int(row["line"])]
    t = tracks.by_target()[row["target"]]
    x, y, z, yaw, f = t.states[list(t.frames).index(sub.frame)]
    corners = project_cuboid(x, y, z, yaw, t.dimensions, f, tracks.camera.cx, tracks.camera.cy)
    p, q = ln.points
    best = min(np.sqrt((np.sum((corners[a] - p) ** 2) + np.sum((corners[b] - q) ** 2)) / 2)
               for a, b in EDGES[ln.entry] for a, b in ((a, b), (b, a)))
    assert float(row["distance_px"]) == pytest.approx(best, abs=0.01)
    # Moving the boxes 0.8 m sideways puts the lines tens of pixels off; the summary says so per frame and target.
    assert any(line.startswith("frame    0 kitti-4:") for line in lines)
    assert lines[-2].startswith(f"all frames: {kept} kept lines")
    assert 5.0 < np.median([float(r["distance_px"]) for r in rows]) < 60.0


def test_interpolation_is_pchip_in_position_and_unwraps_yaw_modulo_pi():
    dims = Dimensions(4.0, 1.8, 1.5)
    states = np.array([[0.0, 1.6, 10.0, 3.1, 700.0], [2.0, 1.6, 12.0, -3.1, 700.0]])
    track = Track("a", dims, np.array([0, 10]), np.array([0.0, 1.0]), states, np.full((2, 5), np.nan),
                  ("ok", "ok"), np.array([5, 5]))
    mid = states_at(track, np.array([0, 5, 10, 11]))
    np.testing.assert_allclose(mid[0], states[0])
    np.testing.assert_allclose(mid[2], states[1])
    np.testing.assert_allclose(mid[1, [0, 1, 2, 4]], [1.0, 1.6, 11.0, 700.0], atol=1e-9)
    assert orientation_error(mid[1, 3], np.pi) < 1e-9  # through pi, not through 0
    assert np.isnan(mid[3]).all()  # after the last state: nothing drawn


def test_bad_input_is_one_clear_error_and_nothing_is_written(sample, tmp_path):
    root, tracks, _, _, _ = sample
    lone = tmp_path / "lone" / "tracks.json"
    lone.parent.mkdir()
    shutil.copy(root / "tracks.json", lone)
    with pytest.raises(InputError, match="--annotations"):
        overlay_cli(lone, tmp_path / "o1")
    assert not (tmp_path / "o1").exists()

    ann = load_annotations(SAMPLE / "annotations.json")
    renamed = tracks._replace(tracks=(tracks.tracks[0]._replace(target="no-such-car"),))
    save_tracks(renamed, tmp_path / "renamed.json")
    with pytest.raises(InputError, match="no-such-car"):
        overlay_cli(tmp_path / "renamed.json", tmp_path / "o2", annotations=SAMPLE / "annotations.json")
    assert not (tmp_path / "o2").exists()

    # A frame image of the wrong size: refused, and the half-drawn folder is removed.
    small = tmp_path / "small"
    (small / "frames").mkdir(parents=True)
    for fr in ann.video.frames:
        img = cv2.imread(str(fr.image))
        cv2.imwrite(str(small / "frames" / fr.image.name), img if fr.index < 20 else img[:300])
    save_annotations(ann._replace(video=ann.video._replace(frames=tuple(
        fr._replace(image=small / "frames" / fr.image.name) for fr in ann.video.frames))), small / "annotations.json")
    with pytest.raises(InputError, match="image_size"):
        overlay(tracks, load_annotations(small / "annotations.json"), tmp_path / "o3", progress=False)
    assert not (tmp_path / "o3").exists()

    (tmp_path / "exists").mkdir()
    code = main(["overlay", str(root / "tracks.json"), "--annotations", str(SAMPLE / "annotations.json"),
                 "--out", str(tmp_path / "exists")])
    assert code == 2
    assert list((tmp_path / "exists").iterdir()) == []


def test_annotations_named_by_the_tracks_are_found(sample, tmp_path):
    _, tracks, _, _, _ = sample
    save_tracks(tracks._replace(params={"annotations": str(SAMPLE / "annotations.json")}), tmp_path / "tracks.json")
    assert main(["overlay", str(tmp_path / "tracks.json"), "--out", str(tmp_path / "o")]) == 0
    assert len(list((tmp_path / "o" / "frames").glob("*.png"))) == 7  # the annotated frames only
    cap = cv2.VideoCapture(str(tmp_path / "o" / "overlay.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 7
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(2.0)  # the sampling rate of the annotated frames
    cap.release()


def test_a_missing_video_extra_is_a_one_line_error(monkeypatch, tmp_path):
    import sys

    import numpy as np

    from popup.errors import InputError
    from popup.render.overlay import write_video

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # as if popup[video] were not installed
    with pytest.raises(InputError, match=r"pip install 'popup\[video\]'"):
        write_video(tmp_path / "o.mp4", [np.zeros((4, 4, 3), np.uint8)], (4, 4), 10.0)


def test_boxes_and_residuals_go_through_the_lens(clip_0000):
    """Issue 10: with camera.distortion, boxes are drawn on the curved image and the residuals are those of
    the undistorted lines (perfect lines on a distorted image: ~0 px; the same lines taken as pinhole: px off)."""
    from conftest import perfect_annotations

    from popup.geometry import Camera, cuboid_corners
    from popup.lens import Distortion, distort_points
    from popup.render.overlay import _Drops, box_pixels, reprojection, source_lens
    from popup.render.style import TRACK_COLOURS, draw_box

    ann = perfect_annotations(clip_0000, workers=2, f_known=True)
    truth = clip_0000.truth._replace(format="popup.tracks/1")
    cam = Camera(ann.camera.f, ann.camera.cx, ann.camera.cy, *ann.video.image_size)
    lens = Distortion("opencv", (-0.3, 0.1, 0.0, 0.0, 0.0))
    bent = ann._replace(camera=ann.camera._replace(distortion=lens), submissions=tuple(
        s._replace(lines=tuple(ln._replace(points=distort_points(ln.points, cam, lens)) for ln in s.lines))
        for s in ann.submissions))
    none = _Drops(frozenset(), frozenset())
    through = [r.distance for r in reprojection(truth, bent, none)]
    ignored = [r.distance for r in reprojection(truth, bent._replace(camera=ann.camera), none)]
    assert max(through) < 0.05 and np.median(ignored) > 1.0
    # The drawn wireframe passes through the lens image of every corner (OpenCV's own projection).
    state = truth.tracks[0].states[0]
    img = np.zeros((cam.height, cam.width, 3), np.uint8)
    draw_box(img, box_pixels(state, truth.tracks[0].dimensions, truth.camera), TRACK_COLOURS[0], 1,
             lens=source_lens(bent, truth.camera))
    corners = cuboid_corners(*state[:4], truth.tracks[0].dimensions)
    K = np.array([[cam.f, 0, cam.cx], [0, cam.f, cam.cy], [0, 0, 1]])
    px, _ = cv2.projectPoints(corners, np.zeros(3), np.zeros(3), K, np.array(lens.coefficients))
    for u, v in px.reshape(-1, 2):
        if 1 <= u < cam.width - 1 and 1 <= v < cam.height - 1:
            assert img[int(round(v)) - 1:int(round(v)) + 2, int(round(u)) - 1:int(round(u)) + 2].any()
