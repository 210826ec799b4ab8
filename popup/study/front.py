"""The simulated crowd's answer to "which end of this length line is the vehicle's front".

Drawn after and apart from the lines (its own random stream), so adding the
answers to a simulated crowd changes nothing else it produced.  A worker
answers with probability ``answered`` and is right with probability
``correct``: the front of a car (head lamps, windscreen, bonnet) is seldom in
doubt in the image, but it is sometimes skipped or slipped.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..annotations import Annotations
from ..estimators.heading import BACK_FACE
from ..geometry import FRONT_FACE, project_cuboid
from ..tracks import Tracks

STREAM = 0xF20
"""Salt of the answers' random stream (apart from the crowd simulator's)."""


class FrontAnswers(NamedTuple):
    answered: float = 0.9
    correct: float = 0.95


SAMPLE_CROWD = FrontAnswers()
"""The answers of the sample scene's crowd."""


def add_front_answers(ann: Annotations, truth: Tracks, seed: int,
                      model: FrontAnswers = SAMPLE_CROWD) -> Annotations:
    """``ann`` with ``front_end`` on its length lines, answered against the true boxes of ``truth``."""
    rng = np.random.default_rng([seed, STREAM])
    cam = truth.camera
    by_target = truth.by_target()
    subs = []
    for s in ann.submissions:
        track = by_target.get(s.target)
        rows = np.flatnonzero(track.frames == s.frame) if track is not None else np.array([], dtype=np.intp)
        if track is None or not len(rows) or not s.lines:
            subs.append(s)
            continue
        x, y, z, yaw = track.states[rows[0], :4]
        px = project_cuboid(x, y, z, yaw, track.dimensions, cam.f, cam.cx, cam.cy)
        front, back = px[FRONT_FACE].mean(axis=0), px[BACK_FACE].mean(axis=0)
        lines = []
        for ln in s.lines:
            if ln.entry != 0:
                lines.append(ln)
                continue
            nearer = int(np.linalg.norm(ln.points[1] - front) + np.linalg.norm(ln.points[0] - back)
                         < np.linalg.norm(ln.points[0] - front) + np.linalg.norm(ln.points[1] - back))
            answered, right = rng.random() < model.answered, rng.random() < model.correct
            lines.append(ln._replace(front_end=(nearer if right else 1 - nearer) if answered else None))
        subs.append(s._replace(lines=tuple(lines)))
    return ann._replace(submissions=tuple(subs))
