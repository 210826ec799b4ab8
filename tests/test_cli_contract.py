"""The command line's contract for a user's mistakes (issue 14, item 7): one line naming the file and field,
exit code 2, nothing half-written, never a traceback."""

import json
import os
from pathlib import Path

import pytest

from popup.cli import main

SCENES = Path(__file__).resolve().parents[1] / "scenes"
ANN = SCENES / "synthetic-crash" / "annotations.json"
KITTI_0001 = SCENES / "kitti-0001"


def _one_line_error(capsys, *needles: str) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, err
    return err


def test_reconstruct_refuses_an_existing_folder_and_force_replaces_it_whole(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "stale.txt").write_text("from an earlier run")
    assert main(["reconstruct", str(ANN), "--method", "baseline", "--out", str(out), "--quiet"]) == 2
    _one_line_error(capsys, str(out), "--force")
    assert sorted(p.name for p in out.iterdir()) == ["stale.txt"]
    assert main(["reconstruct", str(ANN), "--method", "baseline", "--out", str(out), "--quiet", "--force"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["filtering.json", "tracks.json"]


@pytest.mark.parametrize("args, needle", [
    (["--particles", "0"], "--particles"), (["--particles", "-5"], "--particles"),
    (["--method", "paper-pf", "--window", "0"], "--window"),
])
def test_absurd_estimator_settings(tmp_path, capsys, args, needle):
    out = tmp_path / "out"
    assert main(["reconstruct", str(ANN), *args, "--out", str(out), "--quiet"]) == 2
    _one_line_error(capsys, needle)
    assert not out.exists()


def test_output_paths_that_cannot_be_written(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main(["reconstruct", str(ANN), "--method", "baseline", "--out", str(blocker / "out"), "--quiet"]) == 2
    _one_line_error(capsys, "cannot write")
    assert main(["reconstruct", str(ANN), "--method", "baseline", "--out", str(blocker), "--quiet", "--force"]) == 2
    _one_line_error(capsys, "not a folder")
    assert blocker.read_text() == ""


@pytest.mark.parametrize("text, needle", [
    ("[" * 20000 + "]" * 20000, "nested too deeply"),
    ('{"format": "popup.annotations/1", "n": ' + "9" * 5000 + "}", "5000 digits"),
])
def test_hostile_json_is_refused_in_one_line(tmp_path, capsys, text, needle):
    f = tmp_path / "ann.json"
    f.write_text(text)
    assert main(["reconstruct", str(f), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    _one_line_error(capsys, str(f), needle)


def test_a_pipe_or_a_folder_is_not_an_input_file(tmp_path, capsys):
    fifo = tmp_path / "ann.json"
    os.mkfifo(fifo)
    assert main(["reconstruct", str(fifo), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    _one_line_error(capsys, "not a regular file")
    assert main(["reconstruct", str(tmp_path), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    _one_line_error(capsys, "not a regular file")


def test_an_absurd_scene_rate_is_refused_before_allocating(tmp_path, capsys):
    tracks = tmp_path / "rec"
    assert main(["reconstruct", str(ANN), "--method", "baseline", "--out", str(tracks), "--quiet"]) == 0
    capsys.readouterr()
    out = tmp_path / "scene.json"
    assert main(["scene", str(tracks / "tracks.json"), "--camera-height", "6.5", "--rate", "1e9",
                 "--out", str(out)]) == 2
    _one_line_error(capsys, "--rate", "scene steps")
    assert not out.exists()


def test_a_scene_reads_its_road_only_from_beside_itself(tmp_path, capsys):
    scene = json.loads((SCENES / "synthetic-crash" / "scene.json").read_text())
    for bad in ("/etc/passwd", "../elsewhere.net.xml", "sub/road.xodr"):
        scene["road"]["source"] = bad
        f = tmp_path / "scene.json"
        f.write_text(json.dumps(scene))
        assert main(["export", str(f), "--to", "kitti", "--out", str(tmp_path / "export")]) == 2
        _one_line_error(capsys, "road.source", "beside the scene")
        assert not (tmp_path / "export").exists()


def test_popup_scene_copies_a_users_road_beside_the_scene(tmp_path, capsys):
    from popup.scene import load_scene

    tracks = tmp_path / "rec"
    assert main(["reconstruct", str(ANN), "--method", "baseline", "--out", str(tracks), "--quiet"]) == 0
    road = tmp_path / "elsewhere" / "user.xodr"
    road.parent.mkdir()
    road.write_text(
        '<OpenDRIVE><header revMajor="1" revMinor="5"/><road length="200" id="1" junction="-1">'
        '<planView><geometry s="0" x="-100" y="-3" hdg="0" length="200"><line/></geometry></planView>'
        '<lanes><laneSection s="0"><left><lane id="1" type="driving"><width a="3.5"/></lane></left>'
        '<center><lane id="0"/></center><right><lane id="-1" type="driving"><width a="3.5"/></lane></right>'
        '</laneSection></lanes></road></OpenDRIVE>')
    out = tmp_path / "scenes" / "scene.json"
    assert main(["scene", str(tracks / "tracks.json"), "--camera-height", "6.5", "--road", str(road),
                 "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["road"]["source"] == "scene-road.xodr" and (out.parent / "scene-road.xodr").is_file()
    assert Path(load_scene(out).road.source) == (out.parent / "scene-road.xodr").resolve()


@pytest.mark.parametrize("args, needle", [
    (["--ego-poses", "auto", "--method", "baseline"], "--ego-poses"),
    (["--ego-poses", "auto", "--camera-height", "-1"], "--camera-height"),
    (["--camera-height", "1.4"], "--camera-height"),
])
def test_reconstruct_refuses_what_auto_poses_cannot_use(tmp_path, capsys, args, needle):
    assert main(["reconstruct", str(KITTI_0001 / "annotations.json"), *args, "--out", str(tmp_path / "rec"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err
    assert not (tmp_path / "rec").exists()


def test_reconstruct_auto_needs_the_frame_images_before_it_estimates(tmp_path, capsys):
    ann = json.loads((KITTI_0001 / "annotations.json").read_text())
    for fr in ann["video"]["frames"]:
        fr.pop("image")
    (tmp_path / "annotations.json").write_text(json.dumps(ann))
    assert main(["reconstruct", str(tmp_path / "annotations.json"), "--ego-poses", "auto",
                 "--out", str(tmp_path / "rec"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "annotations.json" in err and "needs the frame images" in err
    assert not (tmp_path / "rec").exists()
