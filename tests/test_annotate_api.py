"""The annotation service over real HTTP: auth, worker isolation, bad bodies, idempotency, export, CLI."""

from __future__ import annotations

import json
import math
import os
import secrets
from pathlib import Path

import httpx
import numpy as np
import pytest

from popup.annotate.db import Database
from popup.annotate.server import ServerProcess
from popup.annotations import parse_annotations
from popup.cli import main

DATA = Path(__file__).parent / "data" / "annotate" / "kitti"
FRAMES = DATA / "image_02" / "0001"


def fresh_postgres_database() -> str:
    """A new, empty database on the server named by POPUP_TEST_POSTGRES (set by `make test`)."""
    psycopg = pytest.importorskip("psycopg")
    server = os.environ.get("POPUP_TEST_POSTGRES")
    if not server:
        pytest.skip("no PostgreSQL server: set POPUP_TEST_POSTGRES=postgresql://user:pass@host/db")
    name = "popup_test_" + secrets.token_hex(4)
    with psycopg.connect(server, autocommit=True) as con:
        con.execute(f"CREATE DATABASE {name}")
    return server.rsplit("/", 1)[0] + "/" + name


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
    assert httpx.get(server.url + "/healthz").json() == {"ok": True, "schema": 1}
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
    ("string-number", 422),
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
    assert st["done"] == 1 and st["assigned"] == 2 and st["per_worker"]["w01"] == {"assigned": 1, "done": 1}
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
