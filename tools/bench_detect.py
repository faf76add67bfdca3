"""Benchmark of the video detector: MediaPipe Holistic and Hands (drakehand.detect) on the shared
real videos, one camera after the other, each in its own detector process; then all cameras of a
recording through ``detect_videos`` with one detector process per core at once.

Prints per camera: frames, seconds (process start and model load included), frames/s, and in how
many frames the body and each hand were found; per recording, the time of all its cameras one after
the other and at once; writes JSON.
Usage: python tools/bench_detect.py [--shared ../shared/data] [--json out/bench/detect.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from drakehand.detect.environment import detector_python
from drakehand.detect.videos import detect_video, detect_videos

BALANCING = "pose2sim_demo/S00_P00_SingleParticipant/S00_P00_T01_BalancingTrial/videos"
HANDS = [f"handpose3d_2cam/media/cam{i}_test.mp4" for i in range(2)]
RUNS = (("pose2sim balancing (1080x1920, 60 fps)", "holistic", [f"{BALANCING}/cam0{i}.mp4" for i in range(1, 5)]),
        ("handpose3d (720x720, 30 fps)", "holistic", HANDS),
        ("handpose3d (720x720, 30 fps)", "hands", HANDS))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared" / "data"))
    parser.add_argument("--json", default="out/bench/detect.json")
    args = parser.parse_args()
    python = detector_python()
    rows, together = [], []
    with tempfile.TemporaryDirectory() as folder:
        for label, solution, videos in RUNS:
            paths = [Path(args.shared) / relative for relative in videos]
            if all(p.exists() for p in paths):
                start = time.perf_counter()
                detect_videos(paths, Path(folder) / "together", solution=solution, progress=False)
                together.append(dict(videos=label, solution=solution, cameras=len(paths), jobs=min(len(paths),
                                     os.cpu_count() or 1), seconds=time.perf_counter() - start))
            for relative in videos:
                video = Path(args.shared) / relative
                if not video.exists():
                    print(f"skipped (absent): {video}")
                    continue
                start = time.perf_counter()
                found = detect_video(python, video, video.stem, Path(folder) / f"{video.stem}.npz", progress=False,
                                     solution=solution)
                seconds = time.perf_counter() - start
                n = len(found.found)
                rows.append(dict(videos=label, solution=solution, camera=video.stem, frames=n, seconds=seconds,
                                 fps=n / seconds,
                                 body=float(found.found[:, 0].mean()), right_hand=float(found.found[:, 1].mean()),
                                 left_hand=float(found.found[:, 2].mean())))
    print(f"video detector benchmark (MediaPipe 0.10.21, model complexity 1), {os.cpu_count()} cores, "
          f"{platform.platform()}\n")
    print(f"{'videos':40} {'solution':8} {'camera':10} {'frames':>6} {'s':>6} {'frames/s':>8} {'body':>5} "
          f"{'right':>5} {'left':>5}")
    for r in rows:
        print(f"{r['videos']:40} {r['solution']:8} {r['camera']:10} {r['frames']:>6} {r['seconds']:>6.1f} "
              f"{r['fps']:>8.1f} {r['body']:>5.2f} {r['right_hand']:>5.2f} {r['left_hand']:>5.2f}")
    print(f"\n{'videos':40} {'solution':8} {'cameras':>7} {'one by one s':>12} {'at once s':>9} {'jobs':>4}")
    for t in together:
        alone = sum(r["seconds"] for r in rows if r["videos"] == t["videos"] and r["solution"] == t["solution"])
        t["one_after_the_other_seconds"] = alone
        print(f"{t['videos']:40} {t['solution']:8} {t['cameras']:>7} {alone:>12.1f} {t['seconds']:>9.1f} "
              f"{t['jobs']:>4}")
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(benchmark="detect", cpu_count=os.cpu_count(), machine=platform.platform(),
                                   rows=rows, together=together), indent=2))
    print(f"wrote {out}")
    return 0 if rows else 1


if __name__ == "__main__":
    sys.exit(main())
