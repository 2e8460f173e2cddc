"""Tracks the bundled clip's 12 query points with the committed model and prints where each
one is in the last frame (run from the repository root after `pip install ./python`).

    python python/examples/track_clip.py [FRAMES_DIR] [QUERIES_CSV]
"""

import sys
import time

import numpy as np

import pointst3r

frames_dir = sys.argv[1] if len(sys.argv) > 1 else "assets/clip"
queries_csv = sys.argv[2] if len(sys.argv) > 2 else "assets/clip/queries.csv"

video = pointst3r.read_frames(frames_dir)                  # uint8 [T, H, W, 3]
queries = np.loadtxt(queries_csv, delimiter=",", comments="#", skiprows=2, ndmin=2)  # (t, x, y)
tracker = pointst3r.Tracker()
start = time.perf_counter()
tracks, visible, scores = tracker.track(video, queries)
secs = time.perf_counter() - start
t = video.shape[0] - 1
print(f"{tracker.name}: {len(queries)} points through {video.shape[0]} frames of "
      f"{video.shape[2]}x{video.shape[1]} in {secs:.2f} s")
for i, (x, y) in enumerate(tracks[:, t]):
    state = "visible" if visible[i, t] else "occluded"
    print(f"query {i}: ({queries[i, 1]:.1f}, {queries[i, 2]:.1f}) -> ({x:.1f}, {y:.1f}) in frame {t}, "
          f"{state}, score {scores[i, t]:.2f}")
