"""tools/still_footage.py: the still-background cells and scores on a hand-made clip (a bright
square crossing a still background), and its refusals."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from still_footage import background_cells, load_tracks, plot, score_tracks  # noqa: E402


def clip():
    """4 frames of 64x48 (256 / 64 = 4: one pixel here is 4 px at 256 wide), a flat grey
    background with a bright 12x12 square moving right 12 px a frame over row band 10-22."""
    rng = np.random.default_rng(0)
    med = rng.integers(90, 110, (48, 64)).astype(np.uint8)
    frames = []
    for t in range(4):
        f = med.copy()
        f[10:22, 12 * t:12 * t + 12] = 250
        frames.append(f)
    # queries (t, x, y): one the square never touches, one it covers in frame 1 only, one it
    # covers in the query frame 0
    q = np.array([[0, 40.5, 40.5], [0, 18.5, 16.5], [0, 5.5, 15.5]])
    return frames, med, q


def test_background_cells_follow_the_square():
    frames, med, q = clip()
    cells = background_cells(frames, med, q, tol=10.0)
    assert cells[0].all()
    assert cells[1].tolist() == [True, False, True, True]
    assert not cells[2].any()          # covered in its own query frame: left out everywhere


def test_scores_count_errors_and_jumps_on_background_cells_only():
    frames, med, q = clip()
    still = np.repeat(q[:, None, 1:3], 4, axis=1)
    moved = still.copy()
    moved[0, 2] += [5.0, 0.0]          # 20 px at 256 wide in frame 2: two jumps (in and out)
    moved[1, 1] += [30.0, 0.0]         # a covered cell: not scored
    moved[0, 3] += [0.3, 0.0]          # 1.2 px at 256 wide: within 2, not within 1
    cells, rows = score_tracks(frames, med, [("still", q, still), ("moved", q, moved)])
    assert int(cells.sum()) == 7
    s, m = rows
    assert s["within"] == [100.0] * 5 and s["jumps"] == 0 and s["median_px"] == 0.0
    assert s["steps"] == 4 and s["steps_passed"] == 1  # query 0: 3 steps; query 1: only t 2 -> 3
    np.testing.assert_allclose(m["within"], [100 * 5 / 7, 100 * 6 / 7, 100 * 6 / 7, 100 * 6 / 7, 100 * 6 / 7])
    assert m["jumps"] == 2 and m["jumps_passed"] == 0
    assert len(m["segments"]) == 2 and s["segments"] == []
    np.testing.assert_allclose(m["segments"][0], [q[0, 1:3], q[0, 1:3] + [5.0, 0.0]])
    # the list names each jump: query 0 into frame 2 (20 px at 256 wide) and back out in frame 3
    assert [(i, t) for i, t, *_ in m["jump_list"]] == [(0, 2), (0, 3)] and s["jump_list"] == []
    i, t, a, b, d = m["jump_list"][0]
    np.testing.assert_allclose([*a, *b, d], [*q[0, 1:3], *(q[0, 1:3] + [5.0, 0.0]), 20.0])


def test_refusals(tmp_path):
    frames, med, q = clip()
    tr = np.repeat(q[:, None, 1:3], 4, axis=1)
    with pytest.raises(SystemExit, match="other queries"):
        score_tracks(frames, med, [("a", q, tr), ("b", q + 1, tr)])
    with pytest.raises(SystemExit, match="3 frames"):
        score_tracks(frames, med, [("a", q, tr[:, :3])])
    bad = tmp_path / "bad.npz"
    np.savez(bad, queries=q[:, :2], tracks=tr)
    with pytest.raises(SystemExit, match="bad.npz"):
        load_tracks(str(bad))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(SystemExit, match="junk.npz"):
        load_tracks(str(tmp_path / "junk.npz"))


def test_plot_writes_a_picture(tmp_path):
    frames, med, q = clip()
    tr = np.repeat(q[:, None, 1:3], 4, axis=1)
    cells, rows = score_tracks(frames, med, [("a", q, tr), ("b", q, tr)])
    plot(med, q, cells, rows, tmp_path / "p.png", "one,two")
    assert (tmp_path / "p.png").stat().st_size > 1000
    with pytest.raises(SystemExit, match="--labels"):
        plot(med, q, cells, rows, tmp_path / "q.png", "one")
