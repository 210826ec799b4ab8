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
TITLE = "document.querySelector('#task-title').textContent"
PROGRESS = "document.querySelector('#progress').textContent"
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

    # httpx's 5 s default is not enough when make test's other worker holds the second core with a
    # particle filter and Chromium shares the first (measured: a ReadTimeout once in 540 tests).
    r = httpx.get(server.url + path, headers={"Authorization": f"Bearer {server.token}"}, timeout=30.0)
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
        page.wait_for_function(f"{TITLE}.startsWith('Frame 2 of 2, vehicle 1 of 1')")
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
        assert [ln.get("front_end") for ln in s["lines"] if ln["entry"] == "length"] == [1, None]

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


# --- issue 11: pointing at targets, the worker's hint, phone, keyboard, two tabs, crowd platforms -----------

SCENE = Path(__file__).parents[1] / "scenes" / "kitti-0001" / "frames"
LABELS_0001 = Path(__file__).parent / "data" / "kitti_0001" / "label_02" / "0001.txt"


def kitti_box(track: int, frame: int) -> list[float]:
    for line in LABELS_0001.read_text().splitlines():
        r = line.split()
        if int(r[0]) == frame and int(r[1]) == track:
            return [float(v) for v in r[6:10]]
    raise KeyError((track, frame))


def docs_shot(page, tmp: Path, name: str, full_page: bool = False) -> None:
    page.screenshot(path=str(tmp / name), full_page=full_page)
    if os.environ.get("POPUP_DOCS_SCREENSHOTS"):
        DOCS.mkdir(parents=True, exist_ok=True)
        shutil.copy(tmp / name, DOCS / name)


def scene_job(tmp: Path, targets: list[str], workers: int = 1, extra: tuple[str, ...] = (),
              create: tuple[str, ...] = ()):
    """kitti-0001 sampled at 2 fps (frames 0, 5, ..., 30), every worker on every frame; ``create``: more options."""
    db = tmp / "popup.db"
    args = ["job", "create", "--db", str(db), "--frames", str(SCENE), "--every", "5", "--workers", str(workers),
            "--assignment", "all", "--id", "k", "--store", str(tmp / "frames"), *create]
    for t in targets:
        args += ["--target", t]
    assert main(args) == 0
    tokens = {w["name"]: w["token"] for w in Database(db).workers("k")}
    return ServerProcess(db, log=tmp / "server.log", extra=extra).start(), tokens, db


def targets_now(server) -> dict:
    targets = requester_get(server, "/api/jobs/k/targets")["targets"]
    return {t["id"]: {f["frame"]: f for f in t["frames"]} for t in targets}


def test_requester_points_at_a_target_and_corrects_a_followed_box(chrome, tmp_path):
    from popup.annotate.following import iou

    server, tokens, db = scene_job(tmp_path, ["kitti-6=car"])
    try:
        page = chrome.new_page(viewport={"width": 1360, "height": 1000}, bypass_csp=True)
        page.goto(f"{server.url}/requester#token={server.token}")
        strip = page.locator(".target[data-target='kitti-6'] .filmstrip")
        strip.wait_for()
        assert strip.locator("figure").count() == 7
        assert "no box yet" in page.locator(".target[data-target='kitti-6'] h4").inner_text()

        def draw(frame: int, box: list[float]) -> None:
            page.locator(f".target[data-target='kitti-6'] figure[data-frame='{frame}']").click()
            canvas = page.locator(f".target[data-target='kitti-6'] .editor[data-frame='{frame}'] canvas")
            canvas.wait_for()
            canvas.scroll_into_view_if_needed()
            r = canvas.bounding_box()
            s = r["width"] / 1242
            page.mouse.move(r["x"] + box[0] * s, r["y"] + box[1] * s)
            page.mouse.down()
            page.mouse.move(r["x"] + box[2] * s, r["y"] + box[3] * s, steps=6)
            page.mouse.up()

        # point: one box around KITTI track 6 on frame 0; Popup follows it to the other six frames
        draw(0, kitti_box(6, 0))
        page.wait_for_selector(".target[data-target='kitti-6'] figure[data-frame='30'].st-followed")
        t = targets_now(server)["kitti-6"]
        assert iou(t[0]["box"], kitti_box(6, 0)) > 0.9 and t[0]["state"] == "marked"  # drawn within a few px
        before = [iou(t[f]["box"], kitti_box(6, f)) for f in range(0, 31, 5)]
        docs_shot(page, tmp_path, "11-requester-pointing.png")
        # correct: frame 30 drifted onto the car in front (track 4); the requester draws the right box there
        assert before[-1] < 0.5
        draw(30, kitti_box(6, 30))
        page.wait_for_selector(".target[data-target='kitti-6'] figure[data-frame='30'].st-marked")
        t = targets_now(server)["kitti-6"]
        after = [iou(t[f]["box"], kitti_box(6, f)) for f in range(0, 31, 5)]
        print("\nkitti-6 hint IoU, one box:  " + " ".join(f"{v:.2f}" for v in before)
              + "\nkitti-6 hint IoU, corrected: " + " ".join(f"{v:.2f}" for v in after))
        assert min(after) >= 0.5
        docs_shot(page, tmp_path, "12-requester-corrected.png")
        # hidden on frame 20, last frame 25: never asked there
        page.locator(".target[data-target='kitti-6'] figure[data-frame='20']").click()
        page.click(".target[data-target='kitti-6'] .editor button.toggle-hidden")
        page.wait_for_selector(".target[data-target='kitti-6'] figure[data-frame='20'].st-hidden")
        page.locator(".target[data-target='kitti-6'] figure[data-frame='25']").click()
        page.click(".target[data-target='kitti-6'] .editor button.set-last")
        page.wait_for_selector(".target[data-target='kitti-6'] figure[data-frame='30'].st-outside")
        t = targets_now(server)["kitti-6"]
        assert t[20]["box"] is None and t[30]["box"] is None and t[25]["box"] is not None
        import httpx

        got = httpx.get(f"{server.url}/task/{tokens['w01']}/api/assignments").json()
        asked = [a["index"] for a in got["assignments"]]
        assert asked == [0, 5, 10, 15, 25]
    finally:
        server.stop()


def hint_pixels(page) -> int:
    """How many pixels of the step-1 canvas have the hint's colour (#ff2dd1)."""
    return page.evaluate("""() => {
        const c = document.getElementById('crop-canvas');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0;
        for (let i = 0; i < d.length; i += 4) if (d[i] > 230 && d[i + 1] < 80 && d[i + 2] > 180) n++;
        return n; }""")


def test_worker_sees_the_hint_zooms_and_says_not_visible(chrome, tmp_path):
    b4, b6 = (",".join(f"{v:g}" for v in kitti_box(t, 0)) for t in (4, 6))
    server, tokens, db = scene_job(tmp_path, [f"kitti-4=toyota-corolla@0:{b4}", f"kitti-6=car@0:{b6}"])
    try:
        page = chrome.new_page(viewport={"width": 1360, "height": 900}, bypass_csp=True)
        w = Worker(page, tmp_path)
        page.goto(f"{server.url}/task/{tokens['w01']}")
        page.click("#start")
        page.wait_for_selector("#step1:not(.hidden)")
        assert page.locator("#progress").inner_text().startswith("Frame 1 of 7, vehicle 1 of 2")
        a = page.evaluate("popupTask.current()")
        assert a["target"] == "kitti-4" and a["hint"] == pytest.approx(kitti_box(4, 0), abs=0.01)
        # a far car (31 px wide): the view starts zoomed on it, and the outline is drawn
        v = page.evaluate("popupTask.view()")
        assert v["zoom"] >= 4
        assert v["x0"] <= a["hint"][0] and v["x0"] + 1242 / v["zoom"] >= a["hint"][2]
        assert hint_pixels(page) > 100
        x, y = w.at("crop", a["hint"][0], a["hint"][1])
        x1, _ = w.at("crop", a["hint"][2], a["hint"][3])
        assert x1 - x > 100  # 31 source px shown over 100 screen px
        docs_shot(page, tmp_path, "13-worker-hint-zoomed.png")
        page.click("#zoom-all")
        assert page.evaluate("popupTask.view().zoom") == 1 and page.locator("#zoom-all").is_disabled()
        page.click("#zoom-in")
        assert page.evaluate("popupTask.view().zoom") == 1.5
        # draw this one, then say "not visible" for the second vehicle in one click
        w.crop([a["hint"][0] - 2, a["hint"][1] - 2, a["hint"][2] + 2, a["hint"][3] + 2])
        page.click("#done-step1")
        for name in ("length", "width", "height"):
            page.click(f"#open-{name}")
            c = a["hint"]
            w.drag("draw", (c[0] + 3, c[3] - 3), (c[2] - 3, c[3] - 5))
            w.answer(0, "null")
            if name == "length":
                w.front(0, "0")
            page.click("#modal-save")
        page.click("#submit")
        page.wait_for_function(f"{PROGRESS}.startsWith('Frame 1 of 7, vehicle 2 of 2')")
        assert page.evaluate("popupTask.current().target") == "kitti-6"
        page.click("#not-visible")
        page.wait_for_function(f"{PROGRESS}.startsWith('Frame 2 of 7, vehicle 1 of 2')")
        subs = {s["target"]: s for s in requester_get(server, "/api/jobs/k/submissions")["submissions"]}
        assert subs["kitti-6"]["not_visible"] is True and subs["kitti-6"]["crop"] is None
        assert [ln["front_end"] for ln in subs["kitti-4"]["lines"] if ln["entry"] == "length"] == [0]
        from popup.annotations import parse_annotations

        ann = parse_annotations(requester_get(server, "/api/jobs/k/annotations"))
        nv = next(s for s in ann.submissions if s.target == "kitti-6")
        assert nv.visible is False and nv.crop is None and nv.lines == () and nv.skips == ()
        assert [ln.front_end for ln in next(s for s in ann.submissions if s.target == "kitti-4").lines
                if ln.entry == 0] == [0]
    finally:
        server.stop()


TOUCH_TARGETS = """() => {
    const small = [];
    const visible = (e) => e.offsetParent !== null && getComputedStyle(e).visibility !== 'hidden';
    for (const e of document.querySelectorAll('button, a, select, input[type=text], label, input[type=radio]')) {
        if (!visible(e)) continue;
        const t = e.matches('input[type=radio]') && e.closest('label') ? e.closest('label') : e;
        const r = t.getBoundingClientRect();
        const size = `${r.width.toFixed(0)}x${r.height.toFixed(0)}`;
        if (r.width < 24 || r.height < 24) small.push(`${t.tagName}#${t.id}.${t.className} ${size}`);
    }
    return small; }"""


def test_phone_width_touch_targets_and_keyboard(chrome, tmp_path):
    b4 = ",".join(f"{v:g}" for v in kitti_box(4, 0))
    server, tokens, db = scene_job(tmp_path, [f"kitti-4=car@0:{b4}"])
    try:
        ctx = chrome.new_context(viewport={"width": 390, "height": 844}, device_scale_factor=2, is_mobile=True,
                                 has_touch=True, bypass_csp=True)
        page = ctx.new_page()
        w = Worker(page, tmp_path)
        page.goto(f"{server.url}/task/{tokens['w01']}")
        page.wait_for_selector("#instructions:not(.hidden)")

        def fits(where: str) -> None:
            assert page.evaluate("document.scrollingElement.scrollWidth") <= 390, where
            assert page.evaluate(TOUCH_TARGETS) == [], where

        fits("instructions")
        page.click("#start")
        page.wait_for_selector("#step1:not(.hidden)")
        fits("step 1")
        assert page.evaluate("popupTask.view().zoom") >= 4  # a 31 px car on a 390 px phone
        docs_shot(page, tmp_path, "14-phone-step1.png")
        a = page.evaluate("popupTask.current()")
        w.crop([a["hint"][0] - 1, a["hint"][1] - 1, a["hint"][2] + 1, a["hint"][3] + 1])
        page.click("#done-step1")
        page.wait_for_selector("#step2:not(.hidden)")
        fits("step 2")
        # keyboard: Tab to "Length", Enter opens the pop-up with the focus inside; Tab stays inside; Esc closes
        page.focus("#back-step1")
        for _ in range(10):
            page.keyboard.press("Tab")
            if page.evaluate("document.activeElement.id") == "open-length":
                break
        assert page.evaluate("document.activeElement.id") == "open-length"
        page.keyboard.press("Enter")
        page.wait_for_selector("#modal:not(.hidden)")
        assert page.evaluate("document.getElementById('modal').contains(document.activeElement)")
        c = a["hint"]
        w.drag("draw", (c[0] + 2, c[3] - 2), (c[2] - 2, c[3] - 4))
        fits("pop-up with a line")
        docs_shot(page, tmp_path, "15-phone-length-front.png")
        seen = set()
        for key in ["Tab"] * 14 + ["Shift+Tab"] * 14:
            page.keyboard.press(key)
            assert page.evaluate("document.getElementById('modal').contains(document.activeElement)"), key
            seen.add(page.evaluate("document.activeElement.id || document.activeElement.name"))
        assert {"modal-cancel", "cannot-draw", "front-0", "closer-0"} <= seen
        page.keyboard.press("Escape")
        assert page.locator("#modal").is_hidden()
        assert page.evaluate("document.activeElement.id") == "open-length"  # focus goes back where it was
    finally:
        server.stop()


def test_two_tabs_conflict_is_shown(chrome, tmp_path):
    b4 = ",".join(f"{v:g}" for v in kitti_box(4, 0))
    server, tokens, db = scene_job(tmp_path, [f"kitti-4=car@0:{b4}"])
    try:
        ctx = chrome.new_context(viewport={"width": 1360, "height": 900}, bypass_csp=True)
        tabs = [ctx.new_page(), ctx.new_page()]
        url = f"{server.url}/task/{tokens['w01']}"
        tabs[0].goto(url)
        tabs[0].click("#start")
        tabs[0].wait_for_selector("#step1:not(.hidden)")
        tabs[1].goto(url)  # the same link in a second tab (same browser storage)
        tabs[1].wait_for_selector("#step1:not(.hidden)")
        c = tabs[0].evaluate("popupTask.current().hint")
        for k, tab in enumerate(tabs):
            w = Worker(tab, tmp_path)
            w.crop([c[0] - 1, c[1] - 1, c[2] + 1, c[3] + 1])
            tab.click("#done-step1")
            for name in ("length", "width", "height"):
                tab.click(f"#open-{name}")
                w.drag("draw", (c[0] + 2 + 3 * k, c[3] - 2), (c[2] - 2, c[3] - 4))
                w.answer(0, "null")
                if name == "length":
                    w.front(0, "null")
                tab.click("#modal-save")
        tabs[0].click("#submit")
        tabs[0].wait_for_function("document.querySelector('#progress').textContent.startsWith('Frame 2')")
        tabs[1].click("#submit")
        tabs[1].wait_for_selector("#message.error:not(.hidden)")
        text = tabs[1].locator("#message").inner_text()
        assert "Not saved" in text and "different lines" in text, text
        docs_shot(tabs[1], tmp_path, "16-two-tabs-conflict.png")
        (s,) = requester_get(server, "/api/jobs/k/submissions")["submissions"]
        assert s["lines"][0]["points"][0][0] == pytest.approx(c[0] + 2, abs=0.6)  # the first tab's line is kept
    finally:
        server.stop()


class StandIn:
    """A stand-in for the crowd platform's externalSubmit endpoint on 127.0.0.1: records what is posted."""

    def __init__(self):
        import http.server
        import threading
        import urllib.parse

        posts = self.posts = []

        class H(http.server.BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802
                n = int(self.headers.get("content-length", 0))
                posts.append((self.path, dict(urllib.parse.parse_qsl(self.rfile.read(n).decode()))))
                self.send_response(200)
                self.send_header("Content-Type", "text/html")
                self.end_headers()
                self.wfile.write(b"<html><body><h1 id='thanks'>HIT submitted</h1></body></html>")

            def log_message(self, *a):
                pass

        self.server = http.server.HTTPServer(("127.0.0.1", 0), H)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self):
        self.server.shutdown()


def test_external_question_flow_against_a_stand_in(chrome, tmp_path):
    stand_in = StandIn()
    b4 = ",".join(f"{v:g}" for v in kitti_box(4, 0))
    server, tokens, db = scene_job(tmp_path, [f"kitti-4=car@0:{b4}"], extra=("--allow-submit-to", stand_in.url))
    try:
        ctx = chrome.new_context(viewport={"width": 1360, "height": 900})  # the CSP enforced: form-action allows it
        page = ctx.new_page()
        base = f"{server.url}/task/{tokens['w01']}"
        # preview (the HIT not yet accepted): instructions only, nothing can start, nothing is recorded
        page.goto(base + "?assignmentId=ASSIGNMENT_ID_NOT_AVAILABLE&hitId=H1")
        page.wait_for_selector("#preview-banner:not(.hidden)")
        assert page.locator("#start").is_disabled()
        assert requester_get(server, "/api/jobs/k/workers")["workers"][0]["platform"] is None
        # accepted: the work, then the final submit to turkSubmitTo/mturk/externalSubmit
        page.goto(base + f"?assignmentId=A1&hitId=H1&workerId=W9&turkSubmitTo={stand_in.url}")
        page.wait_for_selector("#instructions:not(.hidden)")
        assert page.locator("#preview-banner").is_hidden()
        page.click("#start")
        for _ in range(7):
            page.wait_for_selector("#step1:not(.hidden)")
            n = page.locator("#progress").inner_text()
            page.click("#not-visible")
            pw.expect(page.locator("#progress")).not_to_have_text(n)
        page.wait_for_selector("#finish:not(.hidden)")
        code = page.locator("#completion-code").inner_text()
        worker = requester_get(server, "/api/jobs/k/workers")["workers"][0]
        assert code and code == worker["completion_code"]
        assert worker["platform"] == {"assignmentId": "A1", "hitId": "H1", "workerId": "W9"}
        docs_shot(page, tmp_path, "17-completion-code.png")
        page.click("#external-submit")
        page.wait_for_selector("#thanks")
        assert stand_in.posts == [("/mturk/externalSubmit", {"assignmentId": "A1", "completion_code": code})]
        # Prolific: the code is shown to paste; no form posts anywhere
        page.goto(base + "?PROLIFIC_PID=P123&STUDY_ID=S1&SESSION_ID=X")
        page.wait_for_selector("#finish:not(.hidden)")
        assert page.locator("#external-form").is_hidden() and "Prolific" in page.locator("#finish-text").inner_text()
    finally:
        server.stop()
        stand_in.close()


def test_requester_sees_the_work_rejects_and_revokes(chrome, tmp_path):
    import httpx

    b4 = ",".join(f"{v:g}" for v in kitti_box(4, 0))
    server, tokens, db = scene_job(tmp_path, [f"kitti-4=car@0:{b4}"], workers=2)
    try:
        page = chrome.new_page(viewport={"width": 1360, "height": 1000}, bypass_csp=True)
        page.goto(f"{server.url}/requester#token={server.token}&refresh=1")
        page.wait_for_selector(".workers")
        assert page.locator(".gallery figure").count() == 0
        assert page.locator(".job .camera").inner_text() == ("camera: unknown, f estimated from the lines, principal "
                                                              "point at the image centre (621, 187.5)")
        # a worker submits; the page shows it by itself, drawn on its frame
        a = httpx.get(f"{server.url}/task/{tokens['w02']}/api/assignments").json()["assignments"]
        hint = a[0]["hint"]
        sub = {"id": "sub-w02-frame0", "frame": a[0]["frame"], "target": "kitti-4",
               "crop": [hint[0] - 1, hint[1] - 1, hint[2] + 1, hint[3] + 1],
               "lines": [{"entry": "length", "points": [[hint[0] + 2, hint[3] - 2], [hint[2] - 2, hint[3] - 3]],
                          "closer_end": None, "front_end": 1},
                         {"entry": "width", "points": [[hint[0] + 2, hint[3] - 6], [hint[2] - 2, hint[3] - 6]],
                          "closer_end": None},
                         {"entry": "height", "skipped": True, "reason": "occluded"}]}
        assert httpx.post(f"{server.url}/task/{tokens['w02']}/api/submissions", json=sub).status_code == 201
        fig = page.locator(".gallery figure[data-id='sub-w02-frame0']")
        fig.wait_for(timeout=10000)
        page.wait_for_timeout(500)
        red = fig.locator("canvas").evaluate("""c => {
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let i = 0; i < d.length; i += 4) if (d[i] > 230 && d[i + 1] < 90 && d[i + 2] < 90) n++;
            return n; }""")
        assert red > 20  # the length line is drawn on the frame
        row = page.locator(".workers tr", has_text="w02")
        assert "s ago" in row.inner_text()
        docs_shot(page, tmp_path, "18-requester-work.png", full_page=True)
        # reject it (the page asks for a reason), revoke w02's link
        page.once("dialog", lambda d: d.accept("wrong vehicle"))
        fig.locator("button.reject").click()
        page.wait_for_selector(".gallery figure.rejected[data-id='sub-w02-frame0']")
        page.wait_for_selector(".left-out li")
        assert "wrong vehicle" in page.locator(".left-out").inner_text()
        r = httpx.get(server.url + "/api/jobs/k/annotations", headers={"Authorization": f"Bearer {server.token}"},
                      timeout=30.0)
        assert r.json()["submissions"] == [] and r.headers["x-popup-left-out"] == "1"
        page.once("dialog", lambda d: d.accept())
        page.locator(".workers tr", has_text="w02").locator("button.revoke").click()
        page.wait_for_selector(".workers tr:has-text('w02') .status-pill.closed")
        worker = chrome.new_page(viewport={"width": 800, "height": 600})
        worker.goto(f"{server.url}/task/{tokens['w02']}")
        assert "withdrawn" in worker.locator("#page-title").inner_text()
        # close the job: the other worker, mid-frame, is told within a minute, not left guessing
        busy = chrome.new_page(viewport={"width": 1360, "height": 900}, bypass_csp=True)
        busy.clock.install()
        busy.goto(f"{server.url}/task/{tokens['w01']}")
        busy.click("#start")
        busy.wait_for_selector("#step1:not(.hidden)")
        page.once("dialog", lambda d: d.accept())
        page.click("button.close-job")
        page.wait_for_selector(".status-pill.closed >> text=closed")
        busy.clock.fast_forward(61_000)
        busy.wait_for_selector("#message.error:not(.hidden)")
        assert "closed this job" in busy.locator("#message").inner_text()
        worker.goto(f"{server.url}/task/{tokens['w01']}")
        worker.wait_for_selector("#finish:not(.hidden)")
        assert worker.locator("#finish-title").inner_text() == "This job is closed"
    finally:
        server.stop()


def test_requester_page_shows_the_camera_file(chrome, tmp_path):
    """A job made with --camera: the requester page says f, the principal point and the lens in one line."""
    import json

    cam = tmp_path / "camera.json"
    cam.write_text(json.dumps({"format": "popup.camera/1", "f": 721.5377, "cx": 609.5593, "cy": 172.854,
                               "image_size": [1242, 375], "pitch": 0.05,
                               "distortion": {"model": "opencv", "coefficients": [-0.2812, 0.0731, 0.00094,
                                                                                  -0.00061, -0.0103]}}))
    server, _, _ = scene_job(tmp_path, ["kitti-6=car"], create=("--camera", str(cam)))
    try:
        page = chrome.new_page(viewport={"width": 1360, "height": 700}, bypass_csp=True)
        page.goto(f"{server.url}/requester#token={server.token}")
        line = page.locator(".job .camera")
        line.wait_for()
        assert line.inner_text() == ("camera: f 721.5 px, cx 609.6 cy 172.9, lens opencv k1=-0.2812 k2=0.0731 "
                                     "p1=0.00094 p2=-0.00061 k3=-0.0103, pitch 2.9 deg")
        assert line.bounding_box()["height"] < 30  # one line at the page's width
        page.screenshot(path=str(tmp_path / "requester-camera.png"))
    finally:
        server.stop()
