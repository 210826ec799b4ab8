"""The annotation service over real HTTP: auth, worker isolation, bad bodies, idempotency, export, CLI."""

from __future__ import annotations

import json
import math
import secrets
from pathlib import Path

import httpx
import numpy as np
import pytest
from conftest import fresh_postgres_database

from popup.annotate.db import Database
from popup.annotate.server import ServerProcess
from popup.annotations import parse_annotations
from popup.cli import main

DATA = Path(__file__).parent / "data" / "annotate" / "kitti"
FRAMES = DATA / "image_02" / "0001"


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def served(request, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("api")
    db = tmp / "popup.db" if request.param == "sqlite" else fresh_postgres_database()
    assert main(["job", "create", "--db", str(db), "--frames", str(FRAMES), "--target", "car-1=toyota-corolla-2019",
                 "--workers", "2", "--id", "j1", "--focal", "721.5377", "--store", str(tmp / "frames")]) == 0
    tokens = {w["name"]: w["token"] for w in Database(db).workers("j1")}
    with ServerProcess(db, log=tmp / "server.log") as server:
        yield server, tokens, db


def body(frame: str, **over):
    b = {"id": secrets.token_hex(8), "frame": frame, "target": "car-1", "crop": [700, 170, 870, 280],
         "lines": [{"entry": "length", "points": [[720, 265], [760, 240]], "closer_end": 0, "seconds": 3.5},
                   {"entry": "width", "points": [[730, 268], [850, 268]], "closer_end": None, "seconds": 2.0},
                   {"entry": "height", "skipped": True, "reason": "occluded", "seconds": 1.0}]}
    b.update(over)
    return b


def frames_of(server, token):
    r = httpx.get(f"{server.url}/task/{token}/api/assignments")
    assert r.status_code == 200
    return r.json()["assignments"]


def count(db: Path | str) -> int:
    return len(Database(db).submissions("j1"))


def test_healthz_and_requester_auth(served):
    server, tokens, _ = served
    assert httpx.get(server.url + "/healthz").json() == {"ok": True, "schema": 3}
    for path in ("/api/jobs", "/api/jobs/j1", "/api/jobs/j1/annotations", "/api/jobs/j1/workers"):
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Bearer {tokens['w01']}"},
                        {"Authorization": server.token}):
            r = httpx.get(server.url + path, headers=headers)
            assert r.status_code == 401, (path, headers)
            assert set(r.json()) == {"error"}  # no data
    r = httpx.get(server.url + "/api/jobs", headers={"Authorization": f"Bearer {server.token}"})
    assert r.status_code == 200 and [j["id"] for j in r.json()["jobs"]] == ["j1"]


def test_worker_isolation(served):
    server, tokens, db = served
    a1, a2 = frames_of(server, tokens["w01"]), frames_of(server, tokens["w02"])
    # two workers, two frames, alternate assignment: w01 has frame 0, w02 frame 1
    assert [a["index"] for a in a1] == [0] and [a["index"] for a in a2] == [1]
    other = a2[0]["frame"]
    before = count(db)
    r = httpx.post(f"{server.url}/task/{tokens['w01']}/api/submissions", json=body(other))
    assert r.status_code == 403
    r = httpx.get(f"{server.url}/task/{tokens['w01']}/api/frames/{other}")
    assert r.status_code == 404
    r = httpx.get(f"{server.url}/task/{tokens['w01']}/api/frames/{a1[0]['frame']}")
    assert r.status_code == 200 and r.content[:4] == b"\x89PNG"
    # unknown tokens and path tricks
    assert httpx.get(f"{server.url}/task/nosuchtoken123/api/assignments").status_code == 404
    assert httpx.get(f"{server.url}/task/{tokens['w01']}/api/frames/..%2F..%2Fpopup.db").status_code == 404
    assert httpx.get(f"{server.url}/api/frames/{a1[0]['frame']}").status_code == 401
    assert count(db) == before


@pytest.mark.parametrize("case,expect", [
    ("malformed", 400), ("nan", 400), ("oversized", 413), ("outside", 422), ("crop-outside", 422),
    ("missing-entry", 422), ("zero-length", 422), ("no-reason", 422), ("extra-field", 422), ("wrong-type", 415),
    ("string-number", 422), ("json-in-a-parameter", 415),
])
def test_bad_bodies_store_nothing(served, case, expect):
    server, tokens, db = served
    frame = frames_of(server, tokens["w01"])[0]["frame"]
    url = f"{server.url}/task/{tokens['w01']}/api/submissions"
    b = body(frame)
    headers = {"Content-Type": "application/json"}
    if case == "malformed":
        content = b'{"id": "abcdefgh", "frame": '
    elif case == "nan":
        content = json.dumps(b).replace("3.5", "NaN").encode()
    elif case == "oversized":
        b["lines"][0]["pad"] = "x" * 70000
        content = json.dumps(b).encode()
    elif case == "wrong-type":
        content, headers = json.dumps(b).encode(), {"Content-Type": "text/plain"}
    elif case == "json-in-a-parameter":
        content, headers = json.dumps(b).encode(), {"Content-Type": "text/plain; x=json"}
    else:
        if case == "outside":
            b["lines"][0]["points"][1] = [1300, 240]
        elif case == "crop-outside":
            b["crop"] = [700, 170, 870, 400]
        elif case == "missing-entry":
            b["lines"] = b["lines"][:2]
        elif case == "zero-length":
            b["lines"][1]["points"] = [[730, 268], [730, 268]]
        elif case == "no-reason":
            del b["lines"][2]["reason"]
        elif case == "extra-field":
            b["admin"] = True
        elif case == "string-number":
            b["lines"][0]["points"][0][0] = "720"
        content = json.dumps(b).encode()
    before = count(db)
    r = httpx.post(url, content=content, headers=headers)
    assert r.status_code == expect, r.text
    assert r.json()["error"]  # a clear message
    assert count(db) == before


def test_idempotent_retry_and_conflict(served):
    server, tokens, db = served
    frame = frames_of(server, tokens["w01"])[0]["frame"]
    url = f"{server.url}/task/{tokens['w01']}/api/submissions"
    b = body(frame)
    b["lines"][2] = {"entry": "height", "skipped": True, "reason": "other", "text": "<script>alert(1)</script>"}
    r1 = httpx.post(url, json=b)
    assert r1.status_code == 201 and r1.json() == {"id": b["id"], "stored": True}
    r2 = httpx.post(url, json=b)  # a retry after a lost reply
    assert r2.status_code == 200 and r2.json() == {"id": b["id"], "stored": False}
    r3 = httpx.post(url, json=body(frame))  # a second, different submission for the same assignment
    assert r3.status_code == 409
    subs = Database(db).submissions("j1")
    assert [s["id"] for s in subs] == [b["id"]]
    assert frames_of(server, tokens["w01"])[0]["done"] is True

    doc = httpx.get(server.url + "/api/jobs/j1/annotations", headers={"Authorization": f"Bearer {server.token}"}).json()
    ann = parse_annotations(doc)
    assert len(ann.submissions) == 1
    s = ann.submissions[0]
    assert s.worker == "w01" and s.frame == 0 and s.target == "car-1"
    assert [ln.points.tolist() for ln in s.lines] == [[[720, 265], [760, 240]], [[730, 268], [850, 268]]]
    assert s.lines[0].closer_end == 0 and s.lines[0].seconds == 3.5
    assert [(sk.entry, sk.reason) for sk in s.skips] == [(2, "<script>alert(1)</script>")]  # stored verbatim
    assert ann.camera.f == pytest.approx(721.5377) and ann.video.image_size == (1242, 375)
    assert ann.targets[0].dimensions.length == pytest.approx(4.63)
    # the status the requester page shows
    st = httpx.get(server.url + "/api/jobs/j1", headers={"Authorization": f"Bearer {server.token}"}).json()
    assert st["done"] == 1 and st["assigned"] == 2
    assert {k: st["per_worker"]["w01"][k] for k in ("assigned", "done", "revoked")} == {"assigned": 1, "done": 1,
                                                                                        "revoked": False}
    assert st["per_worker"]["w01"]["last_seen"] > 0
    assert st["time_per_entry"]["length"]["median_s"] == 3.5
    assert st["skips"] == [{"worker": "w01", "frame": 0, "target": "car-1", "entry": "height",
                            "reason": "<script>alert(1)</script>"}]
    # pages are served with a script policy that forbids inline script
    page = httpx.get(server.url + "/requester")
    assert "script-src 'self'" in page.headers["content-security-policy"]


def test_cli_job_commands(served, tmp_path, capsys):
    server, tokens, db = served
    assert main(["job", "status", "--db", str(db), "j1"]) == 0
    out = capsys.readouterr().out
    assert "assignments done" in out and "w01" in out
    dest = tmp_path / "out" / "annotations.json"
    assert main(["job", "export", "--db", str(db), "j1", "--out", str(dest)]) == 0
    from popup.annotations import load_annotations

    ann = load_annotations(dest)
    assert ann.video.frames[0].image.is_file()  # image paths relative to the file resolve
    assert main(["job", "status", "--db", str(db), "nope"]) == 2
    assert main(["job", "create", "--db", str(db), "--frames", str(FRAMES), "--target", "car-1=toyoda"]) == 2
    assert main(["job", "create", "--db", str(db), "--frames", "10", "--target", "car-1=car"]) == 2
    assert main(["job", "create", "--db", str(db), "--frames", str(FRAMES), "--target", "car-1"]) == 2
    assert main(["job", "create", "--db", str(tmp_path / "x.db"), "--video", str(tmp_path / "none.mp4"),
                 "--frames", "3", "--target", "car-1=car"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 5 and all(line.startswith("popup job: error:") for line in err.splitlines())


def test_video_sampling(tmp_path, capsys):
    import cv2
    import numpy as np

    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (320, 240))
    for i in range(30):
        img = np.zeros((240, 320, 3), np.uint8)
        cv2.putText(img, str(i), (100, 150), cv2.FONT_HERSHEY_SIMPLEX, 3, (255, 255, 255), 5)
        writer.write(img)
    writer.release()
    db = tmp_path / "v.db"
    assert main(["job", "create", "--db", str(db), "--video", str(video), "--fps", "2", "--frames", "4",
                 "--target", "car-1=3.9x1.6x1.5", "--workers", "3", "--id", "v"]) == 0
    frames = Database(db).frames("v")
    assert [f["index"] for f in frames] == [0, 5, 10, 15]  # 10 fps video sampled at 2/s
    assert [f["time"] for f in frames] == pytest.approx([0, 0.5, 1.0, 1.5])
    assert all(Path(f["path"]).is_file() for f in frames)
    # paper's protocol: each worker every other frame, each frame half the workers
    per = {w["name"]: [a["index"] for a in Database(db).assignments(w["token"])] for w in Database(db).workers("v")}
    assert per == {"w01": [0, 10], "w02": [5, 15], "w03": [0, 10]}
    doc = json.loads(json.dumps(__import__("popup.annotate.jobs", fromlist=["x"]).export_document(Database(db), "v")))
    assert doc["video"]["fps"] == 10.0 and math.isclose(doc["targets"][0]["dimensions"]["width"], 1.6)


def test_vehicle_knowledge_base():
    from popup.annotate.vehicles import VEHICLES, lookup, parse_target

    assert all(v.source and 0.5 < v.dimensions.length < 20 for v in VEHICLES.values())
    tid, v = parse_target("car-1=toyota-corolla-2019")
    assert tid == "car-1" and v.dimensions == (4.630, 1.780, 1.435)
    assert lookup("tesla-model-3").dimensions.width == 1.849  # unique prefix
    assert lookup("4.5x1.8x1.5").dimensions == (4.5, 1.8, 1.5)
    # A generic class is what its source says: the median of the listed models, to the centimetre.
    sedans = ("toyota-camry-2018", "honda-accord-2018", "nissan-altima-2019", "chevrolet-malibu-2016")
    assert all(VEHICLES[m].label in VEHICLES["sedan"].source for m in sedans)
    np.testing.assert_allclose(VEHICLES["sedan"].dimensions,
                               np.median([VEHICLES[m].dimensions for m in sedans], axis=0), atol=0.005)


# --- issue 11/14: pointing at targets, conflicts, rejecting, revoking, closing, links, failed creates -----------

SCENE = Path(__file__).parents[1] / "scenes" / "kitti-0001" / "frames"
LABELS = Path(__file__).parent / "data" / "kitti_0001" / "label_02" / "0001.txt"


def kitti_box(track: int, frame: int) -> list[float]:
    for line in LABELS.read_text().splitlines():
        r = line.split()
        if int(r[0]) == frame and int(r[1]) == track:
            return [float(v) for v in r[6:10]]
    raise KeyError((track, frame))


@pytest.fixture(params=["sqlite", "postgresql"])
def fresh(request, tmp_path):
    """A new job on kitti-0001 (7 frames at 2 fps, two targets pointed at on frame 0), one worker doing all."""
    db = tmp_path / "popup.db" if request.param == "sqlite" else fresh_postgres_database()
    b4, b6 = (",".join(f"{v:g}" for v in kitti_box(t, 0)) for t in (4, 6))
    assert main(["job", "create", "--db", str(db), "--frames", str(SCENE), "--every", "5", "--target",
                 f"kitti-4=car@0:{b4}", "--target", f"kitti-6=car@0:{b6}", "--workers", "2", "--assignment", "all",
                 "--id", "k", "--store", str(tmp_path / "frames"), "--url", "https://popup.example.org"]) == 0
    tokens = {w["name"]: w["token"] for w in Database(db).workers("k")}
    with ServerProcess(db, log=tmp_path / "server.log") as server:
        yield server, tokens, db


def req(server, method, path, **kw):
    return httpx.request(method, server.url + path, headers={"Authorization": f"Bearer {server.token}"}, **kw)


def assignments(server, token):
    r = httpx.get(f"{server.url}/task/{token}/api/assignments")
    assert r.status_code == 200, r.text
    return r.json()


def test_targets_followed_hidden_and_ranged(fresh, capsys):
    from popup.annotate.following import iou

    server, tokens, db = fresh
    assert main(["job", "targets", "--db", str(db), "k", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    t4 = next(t for t in rep["targets"] if t["id"] == "kitti-4")
    assert [f["frame"] for f in t4["frames"]] == [0, 5, 10, 15, 20, 25, 30]
    ious = [iou(f["box"], kitti_box(4, f["frame"])) for f in t4["frames"]]
    print("\nkitti-4 hint IoU per sampled frame: " + " ".join(f"{v:.2f}" for v in ious))
    assert min(ious) >= 0.5 and t4["frames"][0]["state"] == "marked"
    # the requester says kitti-6 is hidden on frame 20 and leaves after frame 25: never asked there
    r = req(server, "POST", "/api/jobs/k/targets/kitti-6/hidden", json={"frame": 20, "hidden": True})
    assert r.status_code == 200
    r = req(server, "POST", "/api/jobs/k/targets/kitti-6/range", json={"first": None, "last": 25})
    assert r.status_code == 200
    frames6 = {f["frame"]: f for f in r.json()["frames"]}
    assert frames6[20]["box"] is None and frames6[20]["state"] == "hidden"
    assert frames6[30]["box"] is None and frames6[30]["state"] == "outside"
    a = assignments(server, tokens["w01"])["assignments"]
    asked = {(x["index"], x["target"]) for x in a}
    assert (20, "kitti-6") not in asked and (30, "kitti-6") not in asked and (20, "kitti-4") in asked
    assert len(a) == 14 - 2 and all(x["hint"] is not None for x in a)
    st = req(server, "GET", "/api/jobs/k").json()
    assert st["assigned"] == 2 * 12 and st["not_asked_absent"] == 2 * 2
    # a submission for a target the requester has marked absent is refused
    frame20 = next(x["frame"] for x in a if x["index"] == 20)
    r = httpx.post(f"{server.url}/task/{tokens['w01']}/api/submissions",
                   json={"id": secrets.token_hex(8), "frame": frame20, "target": "kitti-6", "not_visible": True})
    assert r.status_code == 409 and "not in this frame" in r.json()["error"]
    # a correction on frame 30 becomes an anchor; bad boxes are refused
    assert req(server, "POST", "/api/jobs/k/targets/kitti-4/box", json={"frame": 30, "box": kitti_box(4, 30)}
               ).json()["frames"][-1]["state"] == "marked"
    for bad in ([10, 10, 5, 20], [0, 0, 2000, 20], [1, 2, 3]):
        assert req(server, "POST", "/api/jobs/k/targets/kitti-4/box", json={"frame": 5, "box": bad}).status_code == 422
    assert req(server, "POST", "/api/jobs/k/targets/kitti-4/box", json={"frame": 7, "box": [1, 1, 50, 50]}
               ).status_code == 422  # not a sampled frame
    assert req(server, "POST", "/api/jobs/k/targets/nope/box", json={"frame": 5, "box": None}).status_code == 404
    assert req(server, "POST", "/api/jobs/nope/targets/kitti-4/hidden", json={"frame": 5, "hidden": True}
               ).status_code == 404
    r = req(server, "POST", "/api/jobs/k/targets/kitti-4/range", json={"first": 25, "last": 5})
    assert r.status_code == 422 and "first frame 25 is after last frame 5" in r.json()["error"]


def test_not_visible_and_front_end(fresh):
    server, tokens, db = fresh
    a = assignments(server, tokens["w01"])["assignments"]
    url = f"{server.url}/task/{tokens['w01']}/api/submissions"
    r = httpx.post(url, json={"id": secrets.token_hex(8), "frame": a[0]["frame"], "target": a[0]["target"],
                              "not_visible": True, "seconds": 1.25})
    assert r.status_code == 201
    b = body(a[1]["frame"], target=a[1]["target"])
    b["lines"][0]["front_end"] = 1
    assert httpx.post(url, json=b).status_code == 201
    bad = body(a[2]["frame"], target=a[2]["target"])
    bad["lines"][1]["front_end"] = 0  # a width line has no front
    assert httpx.post(url, json=bad).status_code == 422
    both = {"id": secrets.token_hex(8), "frame": a[2]["frame"], "target": a[2]["target"], "not_visible": True,
            "crop": [1, 1, 20, 20]}
    assert httpx.post(url, json=both).status_code == 422
    doc = req(server, "GET", "/api/jobs/k/annotations").json()
    ann = parse_annotations(doc)
    nv = next(s for s in ann.submissions if s.frame == a[0]["index"] and s.target == a[0]["target"])
    assert nv.visible is False and nv.crop is None and nv.lines == () and nv.skips == ()
    drawn_ann = next(s for s in ann.submissions if s.frame == a[1]["index"] and s.target == a[1]["target"])
    assert [ln.front_end for ln in drawn_ann.lines] == [1, None]
    stored = req(server, "GET", "/api/jobs/k/submissions").json()["submissions"]
    assert [s["not_visible"] for s in stored if s["target"] == a[0]["target"] and s["frame"] == a[0]["index"]] == [True]
    drawn = next(s for s in stored if s["id"] == b["id"])
    assert drawn["lines"][0]["front_end"] == 1


def test_same_id_different_body_is_a_conflict(fresh):
    server, tokens, db = fresh
    a = assignments(server, tokens["w01"])["assignments"][0]
    url = f"{server.url}/task/{tokens['w01']}/api/submissions"
    b = body(a["frame"], target=a["target"])
    assert httpx.post(url, json=b).status_code == 201
    assert httpx.post(url, json=b).status_code == 200  # a retry
    other = json.loads(json.dumps(b))
    other["lines"][0]["points"] = [[700, 265], [760, 240]]  # a second tab's different lines, same id
    r = httpx.post(url, json=other)
    assert r.status_code == 409 and "different lines" in r.json()["error"]
    (s,) = [s for s in Database(db).submissions("k") if s["id"] == b["id"]]
    assert s["body"]["lines"][0]["points"] == [[720, 265], [760, 240]]


def test_reject_revoke_close(fresh, tmp_path, capsys):
    server, tokens, db = fresh
    a1 = assignments(server, tokens["w01"])["assignments"]
    a2 = assignments(server, tokens["w02"])["assignments"]
    ids = []
    for tok, a in (("w01", a1[0]), ("w02", a2[0]), ("w02", a2[1])):
        b = body(a["frame"], target=a["target"])
        assert httpx.post(f"{server.url}/task/{tokens[tok]}/api/submissions", json=b).status_code == 201
        ids.append(b["id"])
    # reject one over the API, all of w02's with the CLI
    r = req(server, "POST", f"/api/submissions/{ids[0]}/reject", json={"reason": "wrong vehicle"})
    assert r.status_code == 200
    assert req(server, "POST", "/api/submissions/nosuchsubmission/reject", json={"reason": "x"}).status_code == 404
    assert main(["job", "reject", "--db", str(db), "k", ids[1], "--reason", "lines off the car"]) == 0
    r = req(server, "GET", "/api/jobs/k/annotations")
    assert r.headers["x-popup-left-out"] == "2" and len(r.json()["submissions"]) == 1
    left = req(server, "GET", "/api/jobs/k/left-out").json()["left_out"]
    assert {lo["id"]: lo["why"] for lo in left} == {ids[0]: "rejected by the requester: wrong vehicle",
                                                    ids[1]: "rejected by the requester: lines off the car"}
    out = tmp_path / "ann.json"
    capsys.readouterr()
    assert main(["job", "export", "--db", str(db), "k", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "1 submissions" in text and "left out 2" in text and "wrong vehicle" in text
    assert len(json.loads(out.read_text())["submissions"]) == 1
    assert main(["job", "reject", "--db", str(db), "k", "nosuch", "--reason", "x"]) == 2
    # revoke w02: its page is a page for a person, its API a 410
    assert main(["job", "revoke", "--db", str(db), "k", "w02"]) == 0
    page = httpx.get(f"{server.url}/task/{tokens['w02']}")
    assert page.status_code == 410 and page.headers["content-type"].startswith("text/html")
    assert "withdrawn" in page.text
    assert httpx.get(f"{server.url}/task/{tokens['w02']}/api/assignments").status_code == 410
    b = body(a2[2]["frame"], target=a2[2]["target"])
    assert httpx.post(f"{server.url}/task/{tokens['w02']}/api/submissions", json=b).status_code == 410
    # close the job: the rest of w01's work is refused with a clear status
    assert req(server, "POST", "/api/jobs/k/close").status_code == 200
    assert assignments(server, tokens["w01"])["closed"] is True
    b = body(a1[1]["frame"], target=a1[1]["target"])
    r = httpx.post(f"{server.url}/task/{tokens['w01']}/api/submissions", json=b)
    assert r.status_code == 410 and "closed" in r.json()["error"]
    assert req(server, "GET", "/api/jobs/k").json()["closed"] is True
    assert main(["job", "close", "--db", str(db), "k"]) == 0  # closing twice is fine


def test_links_from_the_configured_url_only(fresh, capsys):
    server, tokens, db = fresh
    r = httpx.get(server.url + "/api/jobs/k/workers",
                  headers={"Authorization": f"Bearer {server.token}", "Host": "evil.example.com"})
    assert r.status_code == 200
    links = [w["link"] for w in r.json()["workers"]]
    assert links == [f"https://popup.example.org/task/{tokens[n]}" for n in ("w01", "w02")]
    capsys.readouterr()
    assert main(["job", "links", "--db", str(db), "k"]) == 0
    assert capsys.readouterr().out.splitlines()[0] == f"w01: https://popup.example.org/task/{tokens['w01']}"
    assert main(["job", "links", "--db", str(db), "k", "--url", "http://10.0.0.5:9000/"]) == 0
    assert capsys.readouterr().out.splitlines()[1] == f"w02: http://10.0.0.5:9000/task/{tokens['w02']}"


def test_security_headers_on_every_response(served):
    server, tokens, _ = served
    frame = frames_of(server, tokens["w01"])[0]["frame"]
    for path in ("/static/task.js", "/static/app.css", "/static/img/crop-good.jpg", f"/task/{tokens['w01']}",
                 f"/task/{tokens['w01']}/api/frames/{frame}", "/healthz", "/nosuchpath"):
        r = httpx.get(server.url + path)
        assert r.headers["x-content-type-options"] == "nosniff", path
        assert "frame-ancestors 'none'" in r.headers["content-security-policy"], path
        assert r.headers["referrer-policy"] == "no-referrer", path


def test_bad_link_is_a_page_for_a_person(served):
    server, _, _ = served
    r = httpx.get(server.url + "/task/nosuchtoken123")
    assert r.status_code == 404 and r.headers["content-type"].startswith("text/html")
    assert "does not work" in r.text and "{" not in r.text.split("<body>")[1]
    assert "script-src 'self'" in r.headers["content-security-policy"]


def test_external_submit_only_to_a_platform(served):
    server, tokens, _ = served
    base = f"{server.url}/task/{tokens['w01']}/api/assignments"
    r = httpx.get(base, params={"assignmentId": "A1", "turkSubmitTo": "https://workersandbox.mturk.com"})
    assert r.json()["external_submit"] == "https://workersandbox.mturk.com/mturk/externalSubmit"
    r = httpx.get(base, params={"assignmentId": "A1", "turkSubmitTo": "https://evil.example.com"})
    assert r.status_code == 422
    r = httpx.get(base, params={"assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": "H1"})
    assert r.json()["preview"] is True


@pytest.mark.parametrize("spec,message", [
    ("car-1=car@0:1,2,3", "expected ID=MODEL@FRAME"),
    ("car-1=car@0:50,50,10,60", "expected x0 < x1"),
    ("car-1=car@0:1000,100,1300,200", "outside the 1242x375 image"),
    ("car-1=car@40:10,10,50,50", "outside the sampled frames"),
])
def test_failed_create_leaves_nothing(tmp_path, capsys, spec, message):
    db = tmp_path / "new.db"
    store = tmp_path / "store"
    assert main(["job", "create", "--db", str(db), "--frames", str(SCENE), "--every", "10", "--target", spec,
                 "--id", "x", "--store", str(store)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not db.exists() and not Path(str(db) + "-wal").exists() and not (store / "x").exists()
    assert main(["job", "create", "--db", str(db), "--frames", str(tmp_path / "none"), "--target", "a=car"]) == 2
    assert not db.exists()


def test_stored_invalid_submission_is_named_and_left_out(served):
    """A row the export's rules refuse (written by an older Popup) no longer blocks the whole job."""
    server, tokens, db = served
    d = Database(db)
    frame = frames_of(server, tokens["w02"])[0]["frame"]
    bad = {"crop": [10.0, 10.0, 10.0, 20.0], "lines": body(frame)["lines"]}
    bad["lines"][2] = {"entry": "height", "skipped": True, "reason": "occluded"}
    d.add_submission("oldbadrow1", tokens["w02"], frame, "car-1", bad)
    r = req(server, "GET", "/api/jobs/j1/annotations")
    assert r.status_code == 200 and r.headers["x-popup-left-out"] == "1"
    assert all(s["worker"] != "w02" for s in r.json()["submissions"])
    (lo,) = req(server, "GET", "/api/jobs/j1/left-out").json()["left_out"]
    assert lo["id"] == "oldbadrow1" and "crop" in lo["why"] and "x0 < x1" in lo["why"]


@pytest.mark.parametrize("max_frames", [900, 4])
def test_box_on_a_video_is_followed_over_its_full_rate_frames(tmp_path, capsys, monkeypatch, max_frames):
    """A textured block crossing a 10 fps video at 7 px per frame, sampled at 2 fps (35 px between samples).

    The box is drawn on frame 3, which is not a sampled frame: only the video's own frames can carry it.
    With a cap of 4 full-rate frames the span is thinned, but the sampled frames and the box's frame stay.
    """
    import cv2

    import popup.annotate.jobs as jobs

    monkeypatch.setattr(jobs, "MAX_FOLLOW_FRAMES", max_frames)

    rng = np.random.default_rng(1)
    texture = (rng.random((50, 80, 3)) * 255).astype(np.uint8)
    texture = cv2.resize(cv2.resize(texture, (20, 12)), (80, 50), interpolation=cv2.INTER_CUBIC)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (480, 240))
    for i in range(30):
        img = np.full((240, 480, 3), 110, np.uint8)
        img[100:150, 40 + 7 * i:120 + 7 * i] = texture
        writer.write(img)
    writer.release()
    db = tmp_path / "v.db"
    x3 = 40 + 21
    assert main(["job", "create", "--db", str(db), "--video", str(video), "--fps", "2", "--target",
                 f"car-1=car@3:{x3},100,{x3 + 80},150", "--workers", "1", "--id", "v"]) == 0
    assert "followed to 6 of 6 sampled frames" in capsys.readouterr().out
    assert main(["job", "targets", "--db", str(db), "v", "--json"]) == 0
    (t,) = json.loads(capsys.readouterr().out)["targets"]
    assert t["anchors"] == {"3": [61.0, 100.0, 141.0, 150.0]}
    for f in t["frames"]:
        want = [40 + 7 * f["frame"], 100, 120 + 7 * f["frame"], 150]
        assert f["state"] == "followed" and np.abs(np.subtract(f["box"], want)).max() <= 3, (f, want)


def test_a_version_1_database_is_migrated(tmp_path, monkeypatch):
    """A database made before schema 2 keeps its jobs and work, and gains boxes, ranges, rejection and revoking,
    and (schema 3) the camera's lens and attitude, unknown for its jobs: their export is what it was."""
    import popup.annotate.db as dbmod
    from popup.annotate.jobs import export_document, job_status

    path = tmp_path / "old.db"
    monkeypatch.setattr(dbmod, "MIGRATIONS", dbmod.MIGRATIONS[:1])
    monkeypatch.setattr(dbmod, "SCHEMA_VERSION", 1)
    old = dbmod.Database(path)
    with old.transaction() as ex:  # the rows a version-1 Popup wrote
        ex("INSERT INTO jobs (id, video_id, fps, width, height, f, cx, cy, source, created) "
           "VALUES ('j', 'v', 10.0, 100, 50, 80.0, NULL, NULL, 'test', 0)")
        ex("INSERT INTO frames (id, job_id, idx, time, path) VALUES ('f0', 'j', 0, 0.0, '/x.png')")
        ex("INSERT INTO targets (job_id, id, label, length, width, height, source) "
           "VALUES ('j', 'car-1', 'car', 4, 2, 1.5, 'test')")
        ex("INSERT INTO workers (token, job_id, name) VALUES ('tok-w01-00000', 'j', 'w01')")
        ex("INSERT INTO assignments (worker_token, frame_id, target_id, position) "
           "VALUES ('tok-w01-00000', 'f0', 'car-1', 0)")
    old.close()
    monkeypatch.undo()
    new = Database(path)
    assert new.schema_version() == 3
    assert new.targets("j")[0]["first"] is None and new.workers_detail("j")[0]["revoked"] is None
    job = new.job("j")
    assert job["closed"] is None and job["distortion"] is None and job["camera_moving"] is None
    assert export_document(new, "j")["camera"] == {"f": 80.0, "cx": 50.0, "cy": 25.0}
    assert job_status(new, "j")["camera_line"] == "camera: f 80.0 px, cx 50 (image centre) cy 25 (image centre), " \
                                                 "no lens distortion given"
