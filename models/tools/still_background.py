"""Does a still background stay still? On the static-camera videos of a pointst3r-synth
dataset (every frame's extrinsics equal), the points on the background (tracks not on moving
objects) do not move; this counts, per predictions file, the frame-to-frame steps of those
points that are longer than a threshold (16 px at 256 pixels wide by default) between
consecutive frames where the ground truth sees the point. Predictions in `pointst3r eval
--write-predictions` layout, tapnet `first` queries.

    python models/tools/still_background.py --dataset data/val10 --predictions argmax.npz viterbi.npz lk.npz
"""
import argparse
import json
import os

import numpy as np


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--predictions", nargs="+", required=True)
    ap.add_argument("--px", type=float, default=16.0, help="jump threshold, pixels at 256 wide")
    a = ap.parse_args()
    meta = json.load(open(os.path.join(a.dataset, "dataset.json")))
    width = meta["width"]
    videos = []
    for name in meta["videos"]:
        ann = np.load(os.path.join(a.dataset, name, "annotations.npz"))
        e = ann["extrinsics_w2c"]
        if np.abs(e - e[0]).max() < 1e-6:
            videos.append((name, ann))
    print(f"{len(videos)} static-camera videos of {len(meta['videos'])}: {', '.join(v[0] for v in videos)}")
    print(f"| predictions | background steps | longer than {a.px:g} px (256 wide) | share |")
    print("|---|---|---|---|")
    for path in a.predictions:
        pred = np.load(path)
        steps = jumps = 0
        for name, ann in videos:
            occ = ann["occluded"]
            keep = np.nonzero((~occ).any(1))[0]
            still = ~ann["dynamic"][keep]
            tr = pred[f"{name}/tracks"] * width * (256.0 / width)     # normalised -> 256 wide
            tr = tr * np.array([1.0, meta["height"] / width])         # y in the same pixels
            vis = ~occ[keep]
            both = vis[:, 1:] & vis[:, :-1] & still[:, None]
            d = np.linalg.norm(tr[:, 1:] - tr[:, :-1], axis=-1)
            steps += int(both.sum())
            jumps += int((both & (d > a.px)).sum())
        print(f"| {path} | {steps} | {jumps} | {100.0 * jumps / max(steps, 1):.2f} % |")


if __name__ == "__main__":
    main()
