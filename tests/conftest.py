"""Shared fixtures: real KITTI ground truth shipped under tests/data (CC BY-NC-SA 3.0, see its README)."""

from __future__ import annotations

import os
import secrets
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from popup.annotations import Annotations
from popup.study.clips import KittiClip, load_clip
from popup.study.crowd import CrowdModel, simulate_crowd

DATA = Path(__file__).parent / "data"
KITTI = DATA / "kitti"


@pytest.fixture(scope="session")
def clip_0000() -> KittiClip:
    """KITTI tracking 0000: the paper's target (a moving car 13-19 m away) at 10 frames, 2 fps."""
    return load_clip(KITTI, "0000")


def perfect_annotations(clip: KittiClip, workers: int = 10, seed: int = 0, f_known: bool = False) -> Annotations:
    """Zero-noise crowd work on the clip's truth; ``workers=2`` gives one set per frame."""
    cam = clip.truth.camera
    ann = simulate_crowd(clip.truth, (cam.width, cam.height), model=replace(CrowdModel.perfect(), workers=workers),
                         seed=seed)
    return ann._replace(camera=ann.camera._replace(f=cam.f)) if f_known else ann


def position_errors(track, truth_track) -> np.ndarray:
    """Distance of bottom centres [m] per frame (NaN where underdetermined)."""
    return np.linalg.norm(track.states[:, :3] - truth_track.states[:, :3], axis=1)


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
