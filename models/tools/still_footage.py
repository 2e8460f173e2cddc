"""Does a still background stay still on *real* footage? OpenCV's sample video `vtest.avi`
(pedestrians walking in front of a fixed camera, 768x576, 795 frames), which Debian ships in the
package `opencv-doc`, has no annotations, but it needs none for this question: wherever nothing
moves over a pixel, a point queried there must stay exactly where it was queried.

    python models/tools/still_footage.py fetch --out data/vtest [--frames 48] [--stride 2]
    pointst3r track --frames data/vtest --grid 16 --decode argmax --out out/still/argmax.npz
    pointst3r track --frames data/vtest --grid 16 --out out/still/viterbi.npz
    python models/tools/still_footage.py lk --frames data/vtest --queries out/still/argmax.npz --out out/still/lk.npz
    python models/tools/still_footage.py score --frames data/vtest out/still/*.npz

`fetch` downloads the package with `apt-get download` (the Debian mirror is the only source),
unpacks it with `dpkg -x`, writes `--frames` frames of the video (every `--stride`-th from
`--start`) as PNGs, and the temporal median of the whole video (every 4th frame) as
`<out>.background.png` beside the folder (which holds only the frames `track` reads). Nothing
of it is committed.

`score` decides, per query and frame, whether the query's pixel shows the still background:
the mean absolute grey difference between the frame and the median background over the 9x9
window around the query is below `--tol` (10 levels) in that frame *and* in the query frame.
There the truth is the query position itself. On those cells it reports, per tracks file (the
`track --out X.npz` layout, or `lk`'s), the share of positions within 1 / 2 / 4 / 8 / 16 px of
the truth (pixels at 256 wide, the benchmark's thresholds) and their mean (delta_avg's
definition on these cells, visibility not scored), and the frame-to-frame steps between two
consecutive background cells longer than `--px` (16 px at 256 wide): jumps. Cells where a
pedestrian covers the point are left out, so a track that follows a pedestrian across the
background is not counted against it; points where a pedestrian passes at some frames count in
the others ("passed over").
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

PACKAGE = "opencv-doc"
VIDEO = "usr/share/doc/opencv-doc/examples/data/vtest.avi"


def grey(img):
    import cv2

    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def fetch(a):
    import cv2
    from PIL import Image

    out = Path(a.out)
    if out.exists() and any(out.iterdir()):
        raise SystemExit(f"error: --out {out}: exists and is not empty (nothing is overwritten)")
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from wallpapers import fetch as fetch_package  # apt-get download + dpkg -x

    with tempfile.TemporaryDirectory() as td:
        video = fetch_package(PACKAGE, Path(td)) / VIDEO
        if not video.is_file():
            raise SystemExit(f"error: the package {PACKAGE} has no {VIDEO}")
        cap = cv2.VideoCapture(str(video))
        frames = []
        while True:
            ok, f = cap.read()
            if not ok:
                break
            frames.append(f[:, :, ::-1])  # BGR -> RGB
        cap.release()
    if len(frames) < a.start + (a.frames - 1) * a.stride + 1:
        raise SystemExit(f"error: {VIDEO} has {len(frames)} frames, fewer than --start {a.start} + "
                         f"--frames {a.frames} x --stride {a.stride} need")
    out.mkdir(parents=True, exist_ok=True)
    for i in range(a.frames):
        Image.fromarray(np.ascontiguousarray(frames[a.start + i * a.stride])).save(out / f"frame_{i:04d}.png")
    med = np.median(np.stack([grey(f) for f in frames[::4]]), axis=0).astype(np.uint8)
    Image.fromarray(med).save(background_path(out))
    print(f"wrote {a.frames} frames of {len(frames)} ({frames[0].shape[1]}x{frames[0].shape[0]}) to {out}, "
          f"the median background to {background_path(out)}")


def background_path(frames_dir: Path) -> Path:
    frames_dir = Path(frames_dir)
    return frames_dir.parent / f"{frames_dir.name}.background.png"


def load_frames(frames_dir: Path):
    from PIL import Image

    files = sorted(Path(frames_dir).glob("frame_*.png"))
    if not files:
        raise SystemExit(f"error: --frames {frames_dir}: no frame_*.png (run `fetch` first)")
    return [np.asarray(Image.open(f).convert("L")) for f in files]


def load_tracks(path: str):
    """-> queries [n,3] (t, x, y raster pixels), tracks [n,T,2] (x, y)."""
    try:
        z = np.load(path)
        q, tr = z["queries"], z["tracks"]
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"error: {path}: not a tracks .npz with 'queries' and 'tracks' ({e})")
    if q.ndim != 2 or q.shape[1] != 3 or tr.ndim != 3 or tr.shape[0] != q.shape[0] or tr.shape[2] != 2:
        raise SystemExit(f"error: {path}: 'queries' {q.shape} / 'tracks' {tr.shape} are not [n,3] / [n,T,2]")
    return q.astype(np.float64), tr.astype(np.float64)


def background_cells(frames, med, queries, tol, half=4):
    """[n,T] bool: the query's (2*half+1)^2 window shows the median background in frame t and in
    the query frame."""
    h, w = med.shape
    n, T = len(queries), len(frames)
    diff = np.zeros((n, T))
    for t, f in enumerate(frames):
        d = np.abs(f.astype(np.float32) - med.astype(np.float32))
        for i, (_, x, y) in enumerate(queries):
            cx, cy = int(np.floor(x)), int(np.floor(y))
            x0, x1 = max(cx - half, 0), min(cx + half + 1, w)
            y0, y1 = max(cy - half, 0), min(cy + half + 1, h)
            diff[i, t] = d[y0:y1, x0:x1].mean()
    bg = diff < tol
    qt = np.round(queries[:, 0]).astype(int)
    return bg & bg[np.arange(n), qt][:, None]


def score_tracks(frames, med, tracks, tol=10.0, px=16.0):
    """frames: grey [H,W] uint8 list; med: the median background; tracks: [(name, queries [n,3],
    tracks [n,T,2])], all with the same queries. -> (cells [n,T], one dict per tracks entry)."""
    h, w = med.shape
    scale = 256.0 / w
    q0 = tracks[0][1]
    cells = background_cells(frames, med, q0, tol)
    passed = cells.any(1) & ~cells.all(1)
    rows = []
    for name, q, tr in tracks:
        if q.shape != q0.shape or not np.allclose(q, q0):
            raise SystemExit(f"error: {name}: other queries than {tracks[0][0]}")
        if tr.shape[1] != len(frames):
            raise SystemExit(f"error: {name}: {tr.shape[1]} frames, the footage has {len(frames)}")
        err = np.linalg.norm(tr - q[:, None, 1:3], axis=-1) * scale
        within = [100.0 * float((err[cells] < t).mean()) for t in (1, 2, 4, 8, 16)]
        step = np.linalg.norm(tr[:, 1:] - tr[:, :-1], axis=-1) * scale
        both = cells[:, 1:] & cells[:, :-1]
        bp = both & passed[:, None]
        jumps_at = list(zip(*np.nonzero(both & (step > px))))
        jump_segments = [(tr[i, t], tr[i, t + 1]) for i, t in jumps_at]
        # each jump: (query, the frame it lands in, from (x, y), to (x, y), length at 256 wide)
        jump_list = [(int(i), int(t) + 1, tuple(tr[i, t]), tuple(tr[i, t + 1]), float(step[i, t]))
                     for i, t in jumps_at]
        rows.append({"name": name, "segments": jump_segments, "jump_list": jump_list, "within": within, "mean": float(np.mean(within)),
                     "median_px": float(np.median(err[cells])), "jumps": int((both & (step > px)).sum()),
                     "steps": int(both.sum()), "jumps_passed": int((bp & (step > px)).sum()),
                     "steps_passed": int(bp.sum())})
    return cells, rows


def score(a):
    from PIL import Image

    frames = load_frames(Path(a.frames))
    bgp = background_path(Path(a.frames))
    if not bgp.is_file():
        raise SystemExit(f"error: {bgp}: the median background is missing (run `fetch` first)")
    med = np.asarray(Image.open(bgp).convert("L"))
    if frames[0].shape != med.shape:
        raise SystemExit(f"error: {bgp}: {med.shape[1]}x{med.shape[0]} but the frames are "
                         f"{frames[0].shape[1]}x{frames[0].shape[0]}")
    cells, rows = score_tracks(frames, med, [(p, *load_tracks(p)) for p in a.tracks], a.tol, a.px)
    untouched = cells.all(1)
    print(f"{cells.shape[0]} queries, {len(frames)} frames: {int(cells.sum())} of {cells.size} cells show the still "
          f"background; {int(untouched.sum())} queries never passed over, "
          f"{int((cells.any(1) & ~untouched).sum())} passed over at some frames")
    print(f"| tracks | < 1 | < 2 | < 4 | < 8 | < 16 px | mean (delta_avg) | median px | jumps > {a.px:g} px "
          f"| of which on passed-over points |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        j, s, jp, sp = r["jumps"], r["steps"], r["jumps_passed"], r["steps_passed"]
        print(f"| {r['name']} | " + " | ".join(f"{v:.2f}" for v in r["within"]) + f" | {r['mean']:.2f} | "
              f"{r['median_px']:.2f} | {j} of {s} ({100.0 * j / max(s, 1):.2f} %) | "
              f"{jp} of {sp} ({100.0 * jp / max(sp, 1):.2f} %) |")
    if a.list:
        q = load_tracks(a.tracks[0])[0]
        for r in rows:
            for i, t, (x0, y0), (x1, y1), d in r["jump_list"]:
                print(f"{r['name']}: query {i} ({q[i, 1]:.1f}, {q[i, 2]:.1f}) frame {t}: "
                      f"({x0:.1f}, {y0:.1f}) -> ({x1:.1f}, {y1:.1f}) (frame pixels), {d:.1f} px at 256 wide"
                      + (" (passed over)" if not cells[i].all() else ""))
    if a.plot:
        plot(med, load_tracks(a.tracks[0])[0], cells, rows, a.plot, a.labels)


def plot(med, q, cells, rows, path, labels=None):
    """One panel per tracks file: the median background, the queries (green: still background
    in every frame, orange: passed over), and every jump as a red segment."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = labels.split(",") if labels else [Path(r["name"]).stem for r in rows]
    if len(names) != len(rows):
        raise SystemExit(f"error: --labels: {len(names)} labels for {len(rows)} tracks files")
    h, w = med.shape
    fig, axes = plt.subplots(1, len(rows), figsize=(3.2 * len(rows), 3.2 * h / w + 0.4), squeeze=False)
    touched = cells.any(1) & ~cells.all(1)
    for ax, r, name in zip(axes[0], rows, names):
        ax.imshow(med, cmap="gray", vmin=0, vmax=255)
        keep = cells.any(1)
        ax.scatter(q[keep & ~touched, 1], q[keep & ~touched, 2], s=2, c="#3c3")
        ax.scatter(q[touched, 1], q[touched, 2], s=4, c="orange")
        for a0, a1 in r["segments"]:
            ax.plot([a0[0], a1[0]], [a0[1], a1[1]], c="red", lw=0.8)
        ax.set_title(f"{name}: {r['jumps']} jumps", fontsize=9)
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


def lk(a):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "baselines"))
    from lk_tracker import track_video

    frames = load_frames(Path(a.frames))
    q, _ = load_tracks(a.queries)
    out = Path(a.out)
    if out.exists():
        raise SystemExit(f"error: --out {out}: exists (nothing is overwritten)")
    # track_video takes (t, y, x) rows
    tracks, occluded = track_video(frames, np.stack([q[:, 0], q[:, 2], q[:, 1]], axis=1))
    np.savez(out, queries=q.astype(np.float32), tracks=tracks.astype(np.float32), visible=~occluded)
    print(f"wrote {out}: {len(q)} Lucas-Kanade tracks over {len(frames)} frames")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("fetch", help="download opencv-doc, write frames of vtest.avi and its median background")
    f.add_argument("--out", required=True)
    f.add_argument("--frames", type=int, default=48)
    f.add_argument("--stride", type=int, default=2)
    f.add_argument("--start", type=int, default=0)
    s = sub.add_parser("score", help="still-background accuracy and jumps of tracks files")
    s.add_argument("--frames", required=True)
    s.add_argument("--tol", type=float, default=10.0, help="grey levels: background where the window differs less")
    s.add_argument("--px", type=float, default=16.0, help="jump threshold, pixels at 256 wide")
    s.add_argument("--plot", help="a PNG: the background, the queries and every jump, one panel per tracks file")
    s.add_argument("--labels", help="comma-separated panel titles for --plot (default: the file names)")
    s.add_argument("--list", action="store_true", help="print every jump: query, frame, from, to, length")
    s.add_argument("tracks", nargs="+")
    k = sub.add_parser("lk", help="OpenCV Lucas-Kanade (models/baselines/lk_tracker.py) on the same queries")
    k.add_argument("--frames", required=True)
    k.add_argument("--queries", required=True, help="a tracks .npz whose queries to track")
    k.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    if a.cmd == "fetch":
        if a.frames < 2 or a.stride < 1 or a.start < 0:
            raise SystemExit("error: --frames must be at least 2, --stride at least 1, --start at least 0")
        fetch(a)
    elif a.cmd == "score":
        score(a)
    else:
        lk(a)


if __name__ == "__main__":
    main()
