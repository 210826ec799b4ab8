"""``popup demo``: the whole flow on both shipped scenes, its outputs, key numbers and output-folder rules."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from popup.cli import main
from popup.demo import FORMAT, RECIPES, run_demo
from popup.errors import InputError
from popup.samples.synthetic_crash import COLLISION_TIME

pytestmark = pytest.mark.slow  # the whole flow on both scenes, ~30 s

EXPORTERS = ("sumo", "mujoco", "usd", "openscenario", "highway", "kitti")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    lines = run_demo(out, progress=False)
    return out, lines, json.loads((out / "summary.json").read_text())


def test_every_stage_writes_its_outputs(demo):
    out, lines, summary = demo
    assert summary["format"] == FORMAT
    assert set(summary["scenes"]) == set(RECIPES)
    for name, scene in summary["scenes"].items():
        folder = out / name
        for path in ("tracks.json", "filtering.json", "scene.json", "overlay/contact_sheet.png",
                     "overlay/overlay.mp4", "verify/summary.txt", "export/scene.json",
                     "export/sumo/replay-traci/fcd.xml"):
            assert (folder / path).is_file(), f"{name}: {path}"
        for exporter in EXPORTERS:
            assert (folder / "export" / exporter).is_dir(), f"{name}: {exporter}"
        for path in scene["outputs"].values():
            assert Path(path).exists() and path in "\n".join(lines)
        assert scene["verified"] is True
    assert lines[-1].startswith("demo finished in ")


def test_key_numbers_are_sane(demo):
    _, lines, summary = demo
    kitti, crash = summary["scenes"]["kitti-0001"], summary["scenes"]["synthetic-crash"]
    assert kitti["position_error_m"]["states"] == 21  # 3 cars x 7 annotated frames
    assert kitti["position_error_m"]["median"] < 2.5
    # Truth has no contact on kitti-0001, nor has the scene: its parked pair touches in 1% of the samples,
    # listed with that probability and not counted as a collision.
    assert kitti["collision_time_s"]["truth"] is None and kitti["collision_time_s"]["scene"] is None
    assert crash["position_error_m"]["median"] < 2.0
    times = crash["collision_time_s"]
    assert times["truth"] == pytest.approx(COLLISION_TIME, abs=0.002)
    for reporter in ("scene", "sumo_boxes", "mujoco"):
        assert times[reporter] == pytest.approx(COLLISION_TIME, abs=0.5), reporter
        # and the simulators replay the scene's own contact to within one 10 Hz step
        assert times[reporter] == pytest.approx(times["scene"], abs=0.1 + 1e-9), reporter
    assert any("position error vs truth" in line for line in lines)
    # The scene reports each contact with its probability over the posterior samples (issue 13).
    crash_contacts = crash["contacts"]
    assert crash_contacts and "probability" in crash_contacts[0]
    assert any(line.startswith("  scene: contact ") and "probability" in line for line in lines)
    # The demo reports how long it took (speed itself is measured in bench/, not asserted here: with
    # kitti-0001 filtered moving and parked it took 123 s under CI's load against a 120-s bound).
    printed = float(lines[-1].removeprefix("demo finished in ").removesuffix(" s"))
    assert summary["seconds"] > 0 and printed == pytest.approx(summary["seconds"], abs=0.06)


def test_rerun_replaces_its_own_folder(demo, capsys):
    out, _, _ = demo
    assert main(["demo", "--out", str(out), "--scenes", "synthetic-crash"]) == 0
    printed = capsys.readouterr().out
    assert "synthetic-crash" in printed and "kitti-0001" not in printed
    assert set(json.loads((out / "summary.json").read_text())["scenes"]) == {"synthetic-crash"}
    assert not (out / "kitti-0001").exists()


def test_refuses_a_folder_it_did_not_write(tmp_path):
    (tmp_path / "mine.txt").write_text("keep me")
    with pytest.raises(InputError, match="not a popup demo output"):
        run_demo(tmp_path, progress=False)
    assert (tmp_path / "mine.txt").read_text() == "keep me"


def test_unknown_scene_is_a_one_line_error(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "out"), "--scenes", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown scene 'nope'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
