"""Benchmark: ``popup overlay`` on the 31 KITTI 0001 frames, ``popup verify`` of all exporters on a 10 s scene.

Targets (issue 5): overlay and video of 31 frames under 5 s; verify of every
exporter on a 10-second scene under 30 s, including the SUMO run and the
MuJoCo renders.  Run from the repository root::

    python bench/bench_overlay_verify.py [--repeat 3]

The overlay draws the sample's ground truth as the tracks (drawing cost does
not depend on where the boxes are), every frame 0-30 (``interpolate``).  The
10 s scene is the test suite's crossing scene (two cars, a camera 6 m up) at
10 Hz, 101 steps; verify renders all 101 frames in MuJoCo.  Prints the
median and the worst of the repeats [s], and the stage times of the last
verify.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from exporter_scenes import SAMPLE, crossing_scene  # noqa: E402

from popup.export import export_scene, exporter_names  # noqa: E402
from popup.render.overlay import overlay_cli  # noqa: E402
from popup.scene import save_scene  # noqa: E402
from popup.tracks import load_tracks, save_tracks  # noqa: E402
from popup.verify import verify_cli  # noqa: E402


def timed(fn) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        truth = load_tracks(SAMPLE / "truth.json", family="popup.truth")
        save_tracks(truth._replace(format="popup.tracks/1"), tmp / "tracks.json")
        overlay_s = []
        for i in range(args.repeat):
            s, _ = timed(lambda i=i: overlay_cli(tmp / "tracks.json", tmp / f"overlay{i}",
                                                 annotations=SAMPLE / "annotations.json", interpolate=True))
            overlay_s.append(s)
        print(f"overlay, 31 KITTI frames (PNGs, contact sheet, H.264 MP4, reprojection.csv): "
              f"median {statistics.median(overlay_s):.2f} s, worst {max(overlay_s):.2f} s (target < 5 s)")

        scene = crossing_scene(n=101)
        save_scene(scene, tmp / "scene.json")
        names = exporter_names()
        export_s, _ = timed(lambda: export_scene(tmp / "scene.json", tmp / "export", names))
        print(f"export of a {scene.times[-1] - scene.times[0]:.0f} s scene ({len(scene.times)} steps) to "
              f"{', '.join(names)}: {export_s:.2f} s")
        verify_s, lines = [], []
        for i in range(args.repeat):
            # A fresh copy each time, so the SUMO run is part of every measurement.
            export_scene(tmp / "scene.json", tmp / f"export{i}", names)
            s, (ok, lines) = timed(lambda i=i: verify_cli(tmp / f"export{i}", tmp / f"verify{i}"))
            assert ok, lines
            verify_s.append(s)
        print(f"verify, all {len(names)} exporters incl. the SUMO run and {len(scene.times)} MuJoCo renders: "
              f"median {statistics.median(verify_s):.2f} s, worst {max(verify_s):.2f} s (target < 30 s)")
        print("last verify:")
        for line in lines:
            print("  " + line)


if __name__ == "__main__":
    main()
