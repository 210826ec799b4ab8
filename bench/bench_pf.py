"""Particle-filter speed: ms per frame-update at 50,000 particles and 15 lines, and whole-clip time.

    python bench/bench_pf.py [--particles 50000] [--repeats 7] [--kitti ROOT --sequence 0000]

One frame-update is what the filter does per frame: residuals of every line
against every particle, the robust log-likelihood, systematic resampling and
a Gaussian jitter of the 5-D state (x, y, z, yaw, f).  Three implementations:
(a) a naive per-particle Python loop, timed on ``--naive-particles`` and
scaled linearly; (b) the numpy path (:func:`popup.likelihood.line_residuals`);
(c) the numba path (:func:`popup.fast.line_residuals_numba`).  The scene is a
KITTI-like car at about 20 m with 5 noisy lines per entry near its edges.
Then ``reconstruct(ann, "pf")`` of a 10-frame one-vehicle clip with each
engine (a synthetic car under the paper crowd model, or a KITTI clip with
``--kitti``).  Times are medians over ``--repeats``; the numba kernel is
compiled (or loaded from its cache) before timing.
"""

from __future__ import annotations

import argparse
import math
import random
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from popup.estimators.engine import Kernels, kernels
from popup.estimators.likelihood import BEHIND_CAMERA_PX, line_residuals, robust_loglik  # noqa: E402
from popup.estimators.pf import PFConfig  # noqa: E402
from popup.estimators.reconstruct import reconstruct  # noqa: E402
from popup.estimators.resampling import systematic_resample  # noqa: E402
from popup.geometry import EDGE_FACES, EDGES, Camera, Dimensions, project_cuboid, visible_faces  # noqa: E402
from popup.study.clips import load_clip, simulate_clip  # noqa: E402
from popup.study.crowd import CrowdModel, simulate_crowd
from popup.tracks import OK, Track, Tracks  # noqa: E402

CAM = Camera(721.5377, 609.5593, 172.854, 1242, 375)
DIMS = Dimensions(4.2, 1.7, 1.5)
TRUTH = np.array([2.0, 1.65, 20.0, 0.6, CAM.f])  # x, y, z [m], yaw [rad], f [px]
SPREAD = np.array([1.0, 0.1, 2.0, 0.3, 40.0])  # particle cloud about the truth
JITTER = np.array([0.05, 0.01, 0.05, 0.02, 1.0])  # per-update random walk
CFG = PFConfig()
HIDDEN_PX2 = -2.0 * CFG.sigma_px**2 * math.log(CFG.hidden_edge)


def scene_lines(rng: np.random.Generator, per_entry: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """``per_entry`` lines per entry on visible projected edges of the truth box, 3 px endpoint noise."""
    corners = project_cuboid(*TRUTH[:4], DIMS, TRUTH[4], CAM.cx, CAM.cy)
    faces = visible_faces(*TRUTH[:4], DIMS)
    points, entries = [], []
    for e in range(3):
        seen = np.flatnonzero(faces[EDGE_FACES[e]].any(-1))
        for g in rng.choice(seen, per_entry):
            points.append(corners[EDGES[e, g]] + 3.0 * rng.standard_normal((2, 2)))
            entries.append(e)
    return np.array(points), np.array(entries, dtype=np.int64)


def frame_update(p: np.ndarray, engine: Kernels, points: np.ndarray, entries: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
    """One filter step on particles ``p (5, N)``: weight (pf's robust likelihood), resample, jitter."""
    log_w = engine.robust(p[0], p[1], p[2], p[3], p[4], DIMS, CAM.cx, CAM.cy, points, entries, HIDDEN_PX2,
                          CFG.sigma_px, CFG.outlier_prob, CFG.outlier_px)
    idx = systematic_resample(log_w, rng)
    return p[:, idx] + JITTER[:, None] * rng.standard_normal(p.shape)


def naive_update(p: list[list[float]], points: list, entries: list, rng: random.Random) -> list[list[float]]:
    """:func:`frame_update` written as per-particle Python loops (the speed baseline)."""
    length, width, height = DIMS
    sigma2, eps, out2 = CFG.sigma_px**2, CFG.outlier_prob, CFG.outlier_px**2
    inlier0 = math.log1p(-eps) - 2.0 * math.log(2.0 * math.pi * sigma2)
    outlier0 = math.log(eps) - 2.0 * math.log(2.0 * math.pi * out2)
    half = [0.5 * length, 0.5 * length, 0.5 * width, 0.5 * width, 0.5 * height, 0.5 * height]
    sx, sz, top = (1, 1, -1, -1, 1, 1, -1, -1), (1, -1, -1, 1, 1, -1, -1, 1), (0, 0, 0, 0, 1, 1, 1, 1)
    log_w = []
    for x, y, z, yaw, f in p:
        c, s = math.cos(yaw), math.sin(yaw)
        uv = []
        for k in range(8):
            xc, zc = 0.5 * length * sx[k], 0.5 * width * sz[k]
            zk = -s * xc + c * zc + z
            if zk > 0:
                uv.append(((c * xc + s * zc + x) * f / zk + CAM.cx, (y - height * top[k]) * f / zk + CAM.cy))
            else:
                uv.append((BEHIND_CAMERA_PX, BEHIND_CAMERA_PX))
        along, side, yc = x * c - z * s, x * s + z * c, y - 0.5 * height
        seen = [d + h < 0 for d, h in zip((along, -along, side, -side, yc, -yc), half)]
        total = 0.0
        for (pt, qt), e in zip(points, entries):
            best = math.inf
            for (a, b), (f0, f1) in zip(EDGES[e], EDGE_FACES[e]):
                (au, av), (bu, bv) = uv[a], uv[b]
                same = (au - pt[0]) ** 2 + (av - pt[1]) ** 2 + (bu - qt[0]) ** 2 + (bv - qt[1]) ** 2
                swap = (au - qt[0]) ** 2 + (av - qt[1]) ** 2 + (bu - pt[0]) ** 2 + (bv - pt[1]) ** 2
                best = min(best, min(same, swap) + (0.0 if seen[f0] or seen[f1] else HIDDEN_PX2))
            inlier, outlier = inlier0 - 0.5 * best / sigma2, outlier0 - 0.5 * best / out2
            hi, lo = max(inlier, outlier), min(inlier, outlier)
            total += hi + math.log1p(math.exp(lo - hi))
        log_w.append(total)
    top_w = max(log_w)
    cdf, acc = [], 0.0
    for lw in log_w:
        acc += math.exp(lw - top_w)
        cdf.append(acc)
    n, u0, j, out = len(p), rng.random(), 0, []
    for i in range(n):
        target = (u0 + i) / n * acc
        while j < n - 1 and cdf[j] <= target:
            j += 1
        out.append([v + s * rng.gauss(0.0, 1.0) for v, s in zip(p[j], JITTER)])
    return out


def median_ms(step: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median wall and CPU (all threads) time of ``step`` [ms]."""
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def synthetic_truth(frames: int = 10) -> Tracks:
    """One car crossing the view at 15-20 m at 8 m/s, frames 0.5 s apart (the paper's 2 fps sampling)."""
    t = 0.5 * np.arange(frames)
    states = np.stack([-8.0 + 3.5 * t, np.full(frames, 1.65), 15.0 + t, np.full(frames, 0.1),
                       np.full(frames, CAM.f)], axis=1)
    track = Track("car", DIMS, 5 * np.arange(frames, dtype=np.int64), t, states, np.full_like(states, np.nan),
                  (OK,) * frames, np.zeros(frames, dtype=np.int64))
    return Tracks("synthetic", {}, CAM, (track,), format="popup.truth/1")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=50_000)
    ap.add_argument("--naive-particles", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--kitti", help="KITTI tracking root: time the whole clip on its sequence instead")
    ap.add_argument("--sequence", default="0000")
    args = ap.parse_args()
    import numba

    from popup.estimators.fast import line_residuals_numba

    numpy_k, numba_k = kernels("numpy"), kernels("numba")

    rng = np.random.default_rng(0)
    points, entries = scene_lines(rng)
    p = TRUTH[:, None] + SPREAD[:, None] * rng.standard_normal((5, args.particles))
    t0 = time.perf_counter()
    frame_update(p[:, :10], numba_k, points, entries, rng)
    compile_s = time.perf_counter() - t0

    small = p[:, :args.naive_particles].T.tolist()
    pts, ents = points.tolist(), entries.tolist()
    py_rng = random.Random(0)
    naive = median_ms(lambda: naive_update(small, pts, ents, py_rng), max(3, args.repeats // 2))
    naive = tuple(t * args.particles / args.naive_particles for t in naive)
    numpy_ms = median_ms(lambda: frame_update(p, numpy_k, points, entries, rng), args.repeats)
    numba_ms = median_ms(lambda: frame_update(p, numba_k, points, entries, rng), args.repeats)
    weight = {name: median_ms(lambda k=k: k(p[0], p[1], p[2], p[3], p[4], DIMS, CAM.cx, CAM.cy, points, entries,
                                            HIDDEN_PX2, lengths=False), args.repeats)
              for name, k in (("numpy", line_residuals), ("numba", line_residuals_numba))}
    r2 = line_residuals(*p[:4], p[4], DIMS, CAM.cx, CAM.cy, points, entries, HIDDEN_PX2)[0]
    log_w = robust_loglik(r2, CFG.sigma_px, CFG.outlier_prob, CFG.outlier_px)
    rest = {"robust_loglik": median_ms(lambda: robust_loglik(r2, CFG.sigma_px, CFG.outlier_prob, CFG.outlier_px),
                                       args.repeats),
            "resample + jitter": median_ms(lambda: p[:, systematic_resample(log_w, rng)]
                                           + JITTER[:, None] * rng.standard_normal(p.shape), args.repeats)}

    if args.kitti:
        sim = simulate_clip(load_clip(args.kitti, args.sequence), CrowdModel.paper(), seed=0)
        ann, clip = sim.annotations, f"KITTI {args.sequence}"
    else:
        ann, clip = simulate_crowd(synthetic_truth(), (CAM.width, CAM.height), model=CrowdModel.paper(),
                                   seed=0), "synthetic"
    whole = {e: median_ms(lambda e=e: reconstruct(ann, "pf", engine=e, progress=False), max(1, args.repeats // 3))
             for e in ("numpy", "numba")}

    n, m = args.particles, len(entries)
    print(f"frame-update, N = {n:,} particles, M = {m} lines (median of {args.repeats}; naive from "
          f"{args.naive_particles} particles, scaled)")
    print(f"{'path':<8}{'wall ms':>10}{'cpu ms':>10}   (cpu: all threads; numba runs {numba.get_num_threads()})")
    rows = {"naive": naive, "numpy": numpy_ms, "numba": numba_ms}
    for name, (wall, cpu) in rows.items():
        print(f"{name:<8}{wall:>10.1f}{cpu:>10.1f}")
    for a, b in (("naive", "numpy"), ("numpy", "numba"), ("naive", "numba")):
        print(f"ratio {a}/{b}: {rows[a][0] / rows[b][0]:.1f}x wall, {rows[a][1] / rows[b][1]:.1f}x cpu")
    print("phases, wall ms: " + ", ".join(f"residuals {k} {v[0]:.1f}" for k, v in weight.items())
          + ", " + ", ".join(f"{k} {v[0]:.1f}" for k, v in rest.items()))
    print(f"numba first call (compile or cache load): {compile_s:.2f} s")
    print(f"whole clip, reconstruct(ann, 'pf'), {clip}, {len(ann.video.frames)} frames, "
          f"{len(ann.targets)} target(s), {CFG.particles:,} particles + {CFG.search_particles:,} focal search:")
    for engine, (wall, cpu) in whole.items():
        print(f"  engine={engine:<6}{wall / 1e3:>7.2f} s wall{cpu / 1e3:>7.2f} s cpu")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
