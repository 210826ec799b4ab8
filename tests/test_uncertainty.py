"""Uncertainty into the scene and the simulators (issue 13): joint samples in popup.scene/1, collisions with
probabilities, and variants in every exporter, on the two shipped sample scenes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scene_cases import HEIGHT, tracks_from_world

from popup.annotations import load_annotations
from popup.errors import InputError
from popup.estimators.pf import PFConfig
from popup.estimators.reconstruct import reconstruct
from popup.samples import synthetic_crash as synthetic
from popup.scene import EGO, load_scene, save_scene
from popup.scene_builder import build_scene
from popup.scene_builder.builder import COLLISION_SAMPLES, variant
from popup.scene_builder.placement import read_ego_poses
from popup.tracks import load_tracks, save_tracks

pytestmark = pytest.mark.slow  # the synthetic crash and kitti-0001 reconstructed and sampled (make test runs it)

ROOT = Path(__file__).resolve().parents[1]
CRASH, KITTI = ROOT / "scenes" / "synthetic-crash", ROOT / "scenes" / "kitti-0001"


@pytest.fixture(scope="module")
def crash_tracks(tmp_path_factory):
    out = tmp_path_factory.mktemp("crash")
    # The pole's pitch beats its neighbours by hundreds of nats: a smaller ground search finds it as well.
    options = PFConfig(ground_particles=2000, fine_particles=2000)
    tracks = reconstruct(load_annotations(CRASH / "annotations.json"), "pf", progress=False, options=options).tracks
    save_tracks(tracks, out / "tracks.json")
    return out / "tracks.json"


@pytest.fixture(scope="module")
def crash_scene(crash_tracks):
    scene = build_scene(load_tracks(crash_tracks), camera_height=synthetic.CAMERA_HEIGHT, samples=20)
    path = crash_tracks.parent / "scene.json"
    save_scene(scene, path)
    return path


@pytest.fixture(scope="module")
def kitti_scene(tmp_path_factory):
    # As the demo runs it: the oxts poses known at reconstruct time too (popup reconstruct --ego-poses).
    poses = read_ego_poses(KITTI / "oxts.txt", KITTI / "calib.txt")
    tracks = reconstruct(load_annotations(KITTI / "annotations.json"), "pf", progress=False, ego_poses=poses).tracks
    path = tmp_path_factory.mktemp("kitti") / "scene.json"
    save_scene(build_scene(tracks, ego_poses=poses, samples=20), path)
    save_tracks(tracks, path.parent / "tracks.json")
    return path


def test_the_crash_is_near_certain_and_its_range_holds_the_true_time(crash_scene):
    (c,) = load_scene(crash_scene).collisions
    assert c.actors == ("car-1", "car-2") and c.samples >= COLLISION_SAMPLES
    assert c.probability >= 0.85
    lo, hi = c.time_range
    assert lo <= synthetic.COLLISION_TIME <= hi and hi - lo < 0.6  # a range, not the whole clip
    assert np.linalg.norm(c.position - [22.4, 2.0]) < 1.5  # the true contact point [m]


@pytest.mark.slow
def test_the_parked_cars_of_kitti_0001_are_unlikely_to_touch(kitti_scene):
    # Filtered in the world as parked, their depths at 46.5 and 52.1 m come out 46.3 +- 1.9 and 51.4 +- 2.5 m,
    # 5.1 m apart (camera frame: 43.4 and 44.1 m, contact probability 0.62); measured p 0.01.
    pairs = {c.actors: c.probability for c in load_scene(kitti_scene).collisions}
    assert pairs.get(("kitti-4", "kitti-6"), 0.0) < 0.2


@pytest.mark.slow
def test_kitti_0001s_parked_cars_are_found_parked_and_pin_f(kitti_scene):
    tracks = load_tracks(kitti_scene.parent / "tracks.json")
    assert [t.posterior.motion for t in tracks.tracks] == ["parked"] * 3  # all three stand at the kerb
    # f from their parallax: 726.7 +- 49.9 px (true 721.5); the camera frame's search gave 705.0 +- 133.9.
    post = tracks.posterior
    assert abs(post.f - 721.5377) < 2.0 * post.f_std and post.f_std < 0.6 * 130.6
    truth = load_tracks(KITTI / "truth.json", family="popup.truth").by_target()
    for t in tracks.tracks:
        true = truth[t.target]
        rows = np.searchsorted(true.frames, t.frames)
        err = np.linalg.norm(t.states[:, [0, 2]] - true.states[rows][:, [0, 2]], axis=1)
        assert np.median(err) < 1.2  # [m] measured 0.25-0.38 (plainly roughened 0.24-0.96; camera frame 0.46-1.51)
        assert np.all(err < 2.0 * np.hypot(t.std[:, 0], t.std[:, 2]))


@pytest.mark.slow
def test_kitti_contacts_are_reported_with_their_probability_not_as_certain(kitti_scene):
    scene = load_scene(kitti_scene)
    assert scene.collisions and all(c.probability is not None and c.samples >= COLLISION_SAMPLES
                                    for c in scene.collisions)
    # Solid boxes: no kept sample has the two parked cars in contact from the first frame.
    assert scene.source["samples"]["drawn"] > scene.source["samples"]["kept"] >= COLLISION_SAMPLES
    assert all(c.time_range[0] > 0.0 for c in scene.collisions)


def test_samples_round_trip_and_centre_on_the_mean(crash_scene):
    scene = load_scene(crash_scene)
    assert scene.samples is not None and scene.samples.size == 20
    assert scene.samples.pitch is not None and np.std(scene.samples.pitch) > 0  # each sample its own attitude
    again = load_scene(crash_scene)
    for a in scene.actors:
        assert a.samples.shape == (20, len(scene.times), 4)
        np.testing.assert_array_equal(a.samples, again.actor(a.id).samples)
        ok = a.present
        spread = a.samples[:, ok, :2].std(axis=0)
        # The samples' mean is the mean trajectory to 3.5 standard errors (the PCHIP resampling and the
        # per-sample attitude are not linear, so a few cm more).
        err = np.abs(a.samples[:, ok, :2].mean(axis=0) - a.pose[ok, :2])
        assert np.all(err < 3.5 * spread / np.sqrt(20) + 0.05)
        cov = a.cov_xy()
        np.testing.assert_allclose(np.sqrt(cov[ok, 0, 0]), a.samples[:, ok, 0].std(axis=0, ddof=1), rtol=1e-9)
    doc = json.loads(crash_scene.read_text())
    assert len(doc["actors"][0]["samples"]["x"]) == 20 and "xy" in doc["actors"][0]["cov"]


def test_samples_are_seeded_and_a_prefix_of_more(crash_tracks):
    tracks = load_tracks(crash_tracks)
    a = build_scene(tracks, camera_height=synthetic.CAMERA_HEIGHT, samples=5)
    b = build_scene(tracks, camera_height=synthetic.CAMERA_HEIGHT, samples=30)
    c = build_scene(tracks, camera_height=synthetic.CAMERA_HEIGHT, samples=5, seed=1)
    np.testing.assert_array_equal(a.actor("car-1").samples, b.actor("car-1").samples[:5])
    # Both count their collisions over the same 200 samples.
    def key(scene):
        return [(x.actors, x.probability, x.time) for x in scene.collisions]

    assert key(a) == key(b)
    diff = np.abs(a.actor("car-1").samples - c.actor("car-1").samples)[:, a.actor("car-1").present]
    assert diff[..., [0, 1, 3]].min() > 0  # z is the road surface in both


def test_a_variant_is_one_sample_with_its_own_contact(crash_scene):
    scene = load_scene(crash_scene)
    v = variant(scene, 3)
    assert v.samples is None and v.source["variant"] == 3
    np.testing.assert_array_equal(v.actor("car-2").pose, scene.actor("car-2").samples[3])
    moving = v.actor("car-2").present
    assert np.nanmedian(v.actor("car-2").speed[moving]) == pytest.approx(10.0, abs=1.5)  # 10 m/s in truth
    assert len(v.collisions) <= 1 and all(c.probability is None for c in v.collisions)
    with pytest.raises(ValueError):
        variant(scene, 20)


def test_samples_need_pf_tracks():
    tracks = tracks_from_world(np.arange(0.0, 4.01, 0.5))
    with pytest.raises(InputError, match="no posterior"):
        build_scene(tracks, camera_height=HEIGHT, samples=3)
    assert all(c.probability is None for c in build_scene(tracks, camera_height=HEIGHT).collisions)


@pytest.mark.parametrize("bad", ["-1", "abc", "2.5", "10001"])
def test_bad_samples_are_one_line_errors(bad, crash_tracks, tmp_path):
    out = tmp_path / "scene.json"
    r = subprocess.run([sys.executable, "-m", "popup.cli", "scene", str(crash_tracks), "--camera-height", "6.5",
                        "--samples", bad, "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--samples" in r.stderr
    assert not out.exists()


@pytest.fixture(scope="module")
def variant_export(crash_scene):
    from popup.export import export_scene

    out = crash_scene.parent / "export"
    written = dict(export_scene(crash_scene, out, ["sumo", "mujoco", "openscenario"], samples=3))
    return out, written


def test_every_variant_passes_the_same_read_back_as_the_mean(variant_export):
    from popup.verify import verify_export

    out, written = variant_export
    assert sorted(p.name for p in out.iterdir()) == ["mujoco", "openscenario", "openscenario-variants", "scene.json",
                                                    "sumo", "variant-000", "variant-001", "variant-002"]
    mean = verify_export(out, progress=False)[0]
    assert mean.ok
    for k in range(3):
        folder = out / f"variant-{k:03d}"
        v, scene, folders = verify_export(folder, progress=False)
        assert v.ok and set(folders) == {"sumo", "mujoco", "openscenario"}, k
        assert scene.source["variant"] == k and scene.samples is None
        # The variant is its sample, not the mean: the read-back follows the sample.
        full = load_scene(out / "scene.json")
        np.testing.assert_array_equal(scene.actor("car-1").pose[:, :2], full.actor("car-1").samples[k][:, :2])


def test_openscenario_distribution_enumerates_the_variants(variant_export):
    import functools
    import os
    import xml.etree.ElementTree as ET

    scenariogeneration = pytest.importorskip("scenariogeneration")
    xmlschema = pytest.importorskip("xmlschema")
    from popup_exporters import openscenario

    out, written = variant_export
    folder = out / "openscenario-variants"
    assert written["openscenario-variants"] == folder / "distribution.xosc"
    schemas = os.path.join(os.path.dirname(os.path.dirname(scenariogeneration.__file__)), "schemas")
    schema = functools.cache(lambda name: xmlschema.XMLSchema(os.path.join(schemas, name)))
    for f in ("distribution.xosc", "variants.xosc", "catalogs/popup_variants.xosc"):
        assert list(schema("OpenSCENARIO_1_2.xsd").iter_errors(str(folder / f))) == [], f
    sets = ET.parse(folder / "distribution.xosc").getroot().findall(".//ParameterValueSet")
    assert len(sets) == 3
    catalog = {t.get("name"): t for t in ET.parse(folder / "catalogs" / "popup_variants.xosc").getroot().iter(
        "Trajectory")}
    for k, vs in enumerate(sets):
        # Resolve the parameters and catalog references as a player does: the template then plays variant k.
        values = {a.get("parameterRef"): a.get("value") for a in vs.findall("ParameterAssignment")}
        root = ET.parse(folder / "variants.xosc").getroot()
        for el in root.iter():
            for key, value in el.attrib.items():
                if value.startswith("$") and el.tag != "CatalogReference":
                    el.set(key, values[value[1:]])
        for follow in root.iter("FollowTrajectoryAction"):
            wrap = follow.find("TrajectoryRef")
            entry = values[wrap.find("CatalogReference").get("entryName")[1:]]
            assert entry.startswith(f"variant-{k:03d}_")
            follow.remove(wrap)
            trajectory = catalog[entry]
            follow.insert(0, trajectory)
        played = out / f"resolved-{k}"
        played.mkdir()
        ET.ElementTree(root).write(played / "scene.xosc")
        shutil.copyfile(out / f"variant-{k:03d}" / "openscenario" / "popup_openscenario.json",
                        played / "popup_openscenario.json")
        got = openscenario.read_back(played)
        want = openscenario.read_back(out / f"variant-{k:03d}" / "openscenario")
        for actor, poses in want.items():
            np.testing.assert_allclose(got[actor].pose, poses.pose, atol=1e-9)
        mean = openscenario.read_back(out / "openscenario")
        assert max(np.abs(mean[a].pose[:, :2] - want[a].pose[:, :2]).max() for a in want) > 0.05  # not the mean


def test_export_samples_must_be_held_by_the_scene(crash_scene, tmp_path):
    r = subprocess.run([sys.executable, "-m", "popup.cli", "export", str(crash_scene), "--to", "sumo",
                        "--samples", "21", "--out", str(tmp_path / "x")], capture_output=True, text=True)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "holds 20 joint samples" in r.stderr
    assert not (tmp_path / "x").exists()


def test_overlay_draws_the_sampled_boxes_spread(crash_tracks, tmp_path):
    import cv2

    from popup.render.overlay import box_pixels, overlay, sample_tracks

    tracks = load_tracks(crash_tracks)
    ann = load_annotations(CRASH / "annotations.json")
    plain = overlay(tracks, ann, tmp_path / "plain", progress=False)
    spread = overlay(tracks, ann, tmp_path / "spread", progress=False, uncertainty=20)
    frame = plain.frames[4]
    a, b = (cv2.imread(str(r.folder / "frames" / f"{frame:06d}.png")).astype(int) for r in (plain, spread))
    changed = np.argwhere(np.abs(a - b).sum(axis=2) > 0)
    assert len(changed) > 200
    # Every changed pixel is inside the sampled boxes' projections (a few px of line width around them).
    corners = np.concatenate([box_pixels(t.states[list(t.frames).index(frame)], t.dimensions, tracks.camera,
                                         tracks.camera_from_ground)
                              for s in sample_tracks(tracks, 20) for t in s.tracks])
    lo, hi = corners.min(axis=0) - 4, corners.max(axis=0) + 4
    assert np.all((changed[:, 1] >= lo[0]) & (changed[:, 1] <= hi[0]) & (changed[:, 0] >= lo[1])
                  & (changed[:, 0] <= hi[1]))
    with pytest.raises(InputError, match="--uncertainty.*no posterior"):
        sample_tracks(tracks._replace(posterior=None), 5)


def test_birdseye_shows_the_fan_and_the_contact_probability(crash_scene, tmp_path):
    import cv2

    from popup.render.birdseye import ellipse, plot_birdseye

    scene = load_scene(crash_scene)
    with_fan = cv2.imread(str(plot_birdseye(scene, tmp_path / "fan.png")))
    bare = scene._replace(samples=None, actors=tuple(a._replace(samples=None) for a in scene.actors))
    without = cv2.imread(str(plot_birdseye(bare, tmp_path / "bare.png")))
    assert with_fan.shape == without.shape
    assert (np.abs(with_fan.astype(int) - without).sum(axis=2) > 0).sum() > 1000
    # The 2-sigma ellipse of a covariance: its semi-axes are twice the principal std.
    ring = ellipse(np.array([[4.0, 0.0], [0.0, 1.0]]))
    np.testing.assert_allclose(np.abs(ring).max(axis=1), [4.0, 2.0], atol=0.01)


def test_the_view_wedge_reaches_every_car_the_first_frame_saw(kitti_scene):
    from matplotlib.path import Path as Outline

    from popup.render.birdseye import WEDGE_MIN_M, view_wedge

    scene = load_scene(kitti_scene)
    cam = scene.camera.position[0, :2]
    cars = [a for a in scene.actors if a.kind != EGO]
    first = np.array([a.pose[0, :2] for a in cars if a.present[0]])
    assert len(first) >= 3  # kitti-0001's parked cars 43-52 m away among them
    wedge = view_wedge(scene)
    assert Outline(wedge).contains_points(first).all()
    # And no deeper than the farthest car it shows: the far side's depth is that car's distance.
    far_side = np.linalg.norm(0.5 * (wedge[1] + wedge[2]) - cam)
    farthest = max(np.linalg.norm(a.pose[a.present, :2] - cam, axis=1).max() for a in cars)
    assert far_side == pytest.approx(max(farthest, WEDGE_MIN_M), abs=0.01)


def test_usd_carries_the_per_state_covariance(crash_scene, tmp_path):
    pytest.importorskip("pxr")
    from pxr import Usd

    from popup_exporters import usd

    scene = load_scene(crash_scene)
    main = usd.export(scene, tmp_path)
    stage = Usd.Stage.Open(str(main))
    for a in scene.actors:
        prim = next(p for p in stage.Traverse() if p.GetCustomDataByKey("trackId") == a.id)
        assert prim.GetCustomDataByKey("posteriorSamples") == 20
        attr = prim.GetAttribute("popup:covXY")
        cov = a.cov_xy()
        for k in np.flatnonzero(a.present)[::7]:
            got = np.array(attr.Get(Usd.TimeCode(scene.times[k] * scene.rate)))
            np.testing.assert_allclose(got, cov[k], rtol=1e-9, atol=1e-12)
    # The mean's read-back is unchanged by the extra attribute.
    back = usd.read_back(tmp_path)
    np.testing.assert_allclose(back["car-1"].pose[:, :2], scene.actor("car-1").pose[scene.actor("car-1").present, :2],
                               atol=1e-6)


def test_a_static_variant_sees_through_its_own_camera(crash_scene):
    from popup.geometry import world_from_camera_rotation

    scene = load_scene(crash_scene)
    v = variant(scene, 5)
    want = world_from_camera_rotation(float(scene.samples.pitch[5]), float(scene.samples.roll[5]))
    np.testing.assert_allclose(v.camera.rotation[0], want, atol=1e-9)
    np.testing.assert_allclose(v.camera.position, scene.camera.position)


def test_the_kept_posterior_is_the_pass_the_estimate_came_from(crash_tracks):
    from popup.estimators.posterior import motion_config, smoothed

    tracks = load_tracks(crash_tracks)
    assert tracks.posterior is not None and tracks.posterior.f_std == 0.0  # the crash's f is given
    G = tracks.camera_from_ground  # the summaries are in the ground frame, the states in the camera frame
    assert G is not None and tracks.ground.attitude == "estimated"
    for t in tracks.tracks:
        m, P, _, _ = smoothed(t.posterior, motion_config(tracks.posterior.transition))
        pose = t.has_pose
        # The file rounds states to 1e-6: the smoothed summaries are the track's states and std.
        np.testing.assert_allclose(m[pose, :3] @ G.T, t.states[pose, :3], atol=2e-6)
        cov = np.einsum("ij,kjl,ml->kim", G, P[:, :3, :3], G)
        np.testing.assert_allclose(np.sqrt(np.diagonal(cov, axis1=1, axis2=2))[pose], t.std[pose, :3], atol=2e-6)


@pytest.mark.slow
def test_kitti_variants_keep_the_ego_and_pass_the_read_back(kitti_scene):
    from popup.export import export_scene
    from popup.verify import verify_export

    out = kitti_scene.parent / "export"
    export_scene(kitti_scene, out, ["sumo", "openscenario"], samples=2)
    for k in range(2):
        v, scene, _ = verify_export(out / f"variant-{k:03d}", progress=False)
        assert v.ok, k
        mean = load_scene(kitti_scene)
        np.testing.assert_array_equal(scene.actor("ego").pose, mean.actor("ego").pose)  # the ego's poses are known
        car, car_mean = scene.actor("kitti-6"), mean.actor("kitti-6")
        assert np.abs(car.pose - car_mean.pose)[car_mean.present].max() > 0.05
