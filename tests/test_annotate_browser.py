"""The worker's task in real headless Chromium (Playwright, Debian's /usr/bin/chromium), and end to end.

A worker reads the instructions, crops, draws lines for two entries, adjusts one, skips the third with a
reason, submits and moves on; the export holds exactly those lines (source-image pixels, within 1 px)
and that skip.  The end-to-end test draws on the projected KITTI ground-truth edges of two frames and
reconstructs the export with the baseline method.  Screenshots of every step go to the test's tmp folder
(and to docs/annotate/ when POPUP_DOCS_SCREENSHOTS=1).  Pages are opened with bypass_csp so that
Playwright may evaluate its waits, and so that escaping is shown without help from the CSP.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from popup.annotate.db import Database
from popup.annotate.server import ServerProcess
from popup.cli import main
from popup.geometry import Dimensions, entry_edges, project_cuboid
from popup.kitti import read_kitti_calib, read_labels, sequence_paths

pw = pytest.importorskip("playwright.sync_api")
pytestmark = pytest.mark.browser

DATA = Path(__file__).parent / "data" / "annotate" / "kitti"
DOCS = Path(__file__).parents[1] / "docs" / "annotate"
CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--disable-quic"]


@pytest.fixture(scope="module")
def chrome():
    if not Path(CHROMIUM).exists():
        pytest.skip("Debian chromium is not installed (apt-get install chromium)")
    with pw.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def truth(frame: int):
    """Projected ground-truth corners [px] of KITTI track 1 in a frame, and its box bbox."""
    paths = sequence_paths(DATA, "0001")
    labels, calib = read_labels(paths.labels), read_kitti_calib(paths.calib)
    row = np.flatnonzero((labels.frame == frame) & (labels.track_id == 1))[0]
    loc = labels.location[row] + calib.t_cam2
    dims = Dimensions(*labels.dimensions[row])
    cam = calib.camera
    corners = project_cuboid(loc[0], loc[1], loc[2], labels.rotation_y[row], dims, cam.f, cam.cx, cam.cy)
    return corners, labels.bbox[row], loc, labels.rotation_y[row], dims, cam


class Worker:
    """Drives the task page through the same mouse events a person makes."""

    def __init__(self, page, shots: Path):
        self.page, self.shots, self.n = page, shots, 0

    def shot(self, name: str) -> None:
        self.n += 1
        self.page.screenshot(path=str(self.shots / f"{self.n:02d}-{name}.png"))

    def at(self, kind: str, x: float, y: float) -> tuple[float, float]:
        return tuple(self.page.evaluate(f"popupTask.toClient('{kind}', {x}, {y})"))

    def drag(self, kind: str, a, b) -> None:
        canvas = {"crop": "#crop-canvas", "preview": "#preview-canvas", "draw": "#draw-canvas"}[kind]
        self.page.locator(canvas).scroll_into_view_if_needed()  # as a person scrolls to see what they draw on
        m = self.page.mouse
        m.move(*self.at(kind, *a))
        m.down()
        m.move(*self.at(kind, *b), steps=8)
        m.up()

    def crop(self, box) -> None:
        self.drag("crop", box[:2], box[2:])

    def answer(self, k: int, value: str) -> None:
        self.page.locator(f"input[name=closer-{k}][value='{value}']").check()

    def front(self, k: int, value: str) -> None:
        self.page.locator(f"input[name=front-{k}][value='{value}']").check()


def start_job(tmp: Path, workers: int, frames_dir: Path, target: str = "car-1=3.772x1.612x1.405",
              extra: tuple[str, ...] = ()) -> tuple[ServerProcess, dict[str, str], Path]:
    db = tmp / "popup.db"
    assert main(["job", "create", "--db", str(db), "--frames", str(frames_dir), "--target", target,
                 "--workers", str(workers), "--assignment", "all", "--id", "kitti", "--focal", "721.5377",
                 "--cx", "609.5593", "--cy", "172.854", "--store", str(tmp / "frames")]) == 0
    tokens = {w["name"]: w["token"] for w in Database(db).workers("kitti")}
    return ServerProcess(db, log=tmp / "server.log", extra=extra).start(), tokens, db


def requester_get(server: ServerProcess, path: str) -> dict:
    import httpx

    r = httpx.get(server.url + path, headers={"Authorization": f"Bearer {server.token}"})
    assert r.status_code == 200, r.text
    return r.json()


def export(server: ServerProcess) -> dict:
    return requester_get(server, "/api/jobs/kitti/annotations")


def test_worker_flow(chrome, tmp_path):
    shots = tmp_path / "screenshots"
    shots.mkdir()
    _, bbox0, *_ = truth(0)
    hint = ",".join(f"{v:.0f}" for v in bbox0)
    server, tokens, db = start_job(tmp_path, 1, DATA / "image_02" / "0001", target=f"car-1=3.772x1.612x1.405@0:{hint}")
    try:
        page = chrome.new_page(viewport={"width": 1360, "height": 900}, bypass_csp=True)
        w = Worker(page, shots)
        page.goto(f"{server.url}/task/{tokens['w01']}")
        page.wait_for_selector("#instructions:not(.hidden)")
        assert page.locator("#instructions img").count() == 5
        w.shot("instructions")
        page.click("#start")
        page.wait_for_selector("#step1:not(.hidden)")
        # the target is outlined (the requester's box) and the picture zoomed on it
        assert page.evaluate("popupTask.current().hint") == pytest.approx(list(np.round(bbox0)), abs=0.01)
        assert page.evaluate("popupTask.view().zoom") >= 2
        assert "Frame 1 of 2, vehicle 1 of 1" in page.locator("#progress").inner_text()
        corners, bbox, *_ = truth(0)
        crop = [bbox[0] - 4, bbox[1] - 4, bbox[2] + 4, bbox[3] + 4]
        w.crop([crop[0] + 30, crop[1] + 20, crop[2] - 30, crop[3] - 20])  # a first, too small box
        w.drag("crop", (crop[2] - 30, crop[3] - 20), (crop[2], crop[3]))  # resize by its corner
        w.drag("crop", ((crop[0] + crop[2]) / 2, (crop[1] + crop[3]) / 2),
               ((crop[0] + crop[2]) / 2 - 30, (crop[1] + crop[3]) / 2 - 20))  # move it
        w.drag("crop", (crop[2] - 30, crop[3] - 20), (crop[2], crop[3]))  # and resize it again
        w.shot("step1-crop")
        got = page.evaluate("popupTask.state().crop")
        assert np.allclose(got, crop, atol=1.5), (got, crop)
        page.reload()  # partial work survives a reload
        page.wait_for_selector("#step1:not(.hidden)")
        assert np.allclose(page.evaluate("popupTask.state().crop"), got, atol=1e-9)
        page.click("#done-step1")
        page.wait_for_selector("#step2:not(.hidden)")
        assert page.locator("#submit").is_disabled()
        w.shot("step2")

        length = entry_edges(corners, 0)
        width = entry_edges(corners, 1)
        page.click("#open-length")
        page.wait_for_selector("#modal:not(.hidden)")
        w.drag("draw", length[0][0], length[0][1])
        w.answer(0, "0")
        assert page.locator("#modal-save").is_disabled()  # the front question is not answered yet
        w.front(0, "1")
        slip = length[2][1] + np.array([12.0, -9.0])  # second line drawn with a slip at its far end...
        w.drag("draw", length[2][0], slip)
        w.answer(1, "null")
        w.front(1, "null")
        w.shot("length-drawn")
        w.drag("draw", slip, length[2][1])  # ...and adjusted by dragging that end dot
        w.shot("length-adjusted")
        page.click("#modal-save")
        page.click("#open-width")
        w.drag("draw", width[1][0], width[1][1])
        w.answer(0, "1")
        w.drag("draw", (bbox[0] + 5, bbox[1] + 5), (bbox[0] + 40, bbox[1] + 30))  # a stray line...
        w.answer(1, "1")
        page.locator("#line-list li").nth(1).locator("button.erase").click()  # ...erased
        w.shot("width")
        page.click("#modal-save")
        page.click("#open-height")
        page.click("#cannot-draw")
        page.check("input[name=reason][value=other]")
        reason = "<script>window.pwned=1</script> mirror & glare"
        page.fill("#reason-text", reason)
        w.shot("height-cannot-draw")
        page.click("#confirm-skip")
        assert page.locator("#open-height").inner_text() == "Height: cannot draw"
        w.shot("ready-to-submit")
        page.click("#submit")
        page.wait_for_function("document.querySelector('#task-title').textContent.startsWith('Frame 2 of 2, vehicle 1 of 1')")
        page.wait_for_selector("#step1:not(.hidden)")
        w.shot("next-frame")

        doc = export(server)
        (s,) = doc["submissions"]
        assert (s["worker"], s["frame"], s["target"]) == ("w01", 0, "car-1")
        assert np.allclose(s["crop"], crop, atol=1.5)
        lines = [ln for ln in s["lines"] if not ln.get("skipped")]
        assert [ln["entry"] for ln in lines] == ["length", "length", "width"]
        for ln, want in zip(lines, [length[0], length[2], width[1]]):
            assert np.abs(np.array(ln["points"]) - want).max() <= 1.0, (ln["points"], want.tolist())
        assert [ln["closer_end"] for ln in lines] == [0, None, 1]
        assert all(ln["seconds"] > 0 for ln in s["lines"])
        skips = [ln for ln in s["lines"] if ln.get("skipped")]
        assert skips == [{"entry": "height", "skipped": True, "reason": reason, "seconds": skips[0]["seconds"]}]
        assert not any("front_end" in ln for ln in s["lines"])  # not in popup.annotations/1 (yet)
        stored = requester_get(server, "/api/jobs/kitti/submissions")["submissions"][0]["lines"]
        assert [ln.get("front_end") for ln in stored if ln["entry"] == "length"] == [1, None]

        # The requester sees progress and the reason as text, never as markup.
        req = chrome.new_page(viewport={"width": 1360, "height": 900}, bypass_csp=True)
        req.goto(f"{server.url}/requester#token={server.token}")
        req.wait_for_selector("table.skips")
        assert req.locator("table.skips td").nth(4).inner_text() == reason
        assert req.evaluate("window.pwned") is None
        assert "1 of 2 assignments done" in req.locator(".summary").inner_text()
        with req.expect_download() as dl:
            req.click("button.export")
        assert dl.value.suggested_filename == "kitti-annotations.json"
        req.screenshot(path=str(shots / f"{w.n + 1:02d}-requester.png"))
        assert page.evaluate("window.pwned") is None
        if os.environ.get("POPUP_DOCS_SCREENSHOTS"):
            DOCS.mkdir(parents=True, exist_ok=True)
            for p in sorted(shots.glob("*.png")):
                shutil.copy(p, DOCS / p.name)
    finally:
        server.stop()


def test_end_to_end_kitti_reconstruction(chrome, tmp_path):
    from popup.annotations import parse_annotations
    from popup.estimators.reconstruct import reconstruct
    from popup.geometry import orientation_error

    server, tokens, db = start_job(tmp_path, 1, DATA / "image_02" / "0001")
    try:
        page = chrome.new_page(viewport={"width": 1360, "height": 900}, bypass_csp=True)
        w = Worker(page, tmp_path)
        page.goto(f"{server.url}/task/{tokens['w01']}")
        page.click("#start")
        for frame in (0, 1):
            page.wait_for_function(f"document.querySelector('#task-title').textContent.startsWith('Frame {frame + 1}')")
            page.wait_for_selector("#step1:not(.hidden)")
            corners, bbox, *_ = truth(frame)
            w.crop([bbox[0] - 3, bbox[1] - 3, bbox[2] + 3, bbox[3] + 3])
            page.click("#done-step1")
            # one visible edge per entry (the baseline averages an entry's lines, so parallel edges would blur):
            # a bottom length edge, the back bottom width edge, a back corner
            for entry, name, edges in ((0, "length", (0,)), (1, "width", (1,)), (2, "height", (2,))):
                page.click(f"#open-{name}")
                for k, e in enumerate(edges):
                    seg = entry_edges(corners, entry)[e]
                    w.drag("draw", seg[0], seg[1])
                    w.answer(k, "null")
                    if name == "length":
                        w.front(k, "null")
                page.click("#modal-save")
            page.click("#submit")
        page.wait_for_selector("#finish:not(.hidden)")
        ann = parse_annotations(export(server))
    finally:
        server.stop()
    assert len(ann.submissions) == 2 and all(len(s.lines) == 3 for s in ann.submissions)
    result = reconstruct(ann, method="baseline", seed=0, progress=False)
    (track,) = result.tracks.tracks
    for i, frame in enumerate((0, 1)):
        _, _, loc, yaw, _, _ = truth(frame)
        x, y, z, yaw_est = track.states[i, :4]
        dist = float(np.linalg.norm(np.array([x, y, z]) - loc))
        print(f"\nframe {frame}: position error {dist:.2f} m at {loc[2]:.1f} m, "
              f"orientation error {np.degrees(orientation_error(yaw, yaw_est)):.1f} deg")
        assert track.status[i] == "ok"
        assert dist < 0.25  # lines within a pixel of the true edges: a few cm at 12-13 m
        assert orientation_error(yaw, yaw_est) < np.radians(3)
