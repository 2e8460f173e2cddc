"""tools/query_cosine.py on the tiny config: its cosines against a direct computation over the
model's own output, the printed table, and its refusals."""
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from query_cosine import load_pngs, main, query_cosines  # noqa: E402

from pointst3r_net.config import get_config  # noqa: E402
from pointst3r_net.model import build_model  # noqa: E402


def frames_dir(tmp_path, n=3, size=(128, 96)):
    rng = np.random.default_rng(1)
    d = tmp_path / "frames"
    d.mkdir()
    for t in range(n):
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(d / f"{t:05d}.png")
    return d


def test_cosines_match_a_direct_computation(tmp_path):
    torch.manual_seed(0)
    cfg = get_config("tiny")
    net = build_model(cfg).eval()
    frames, size = load_pngs(frames_dir(tmp_path), cfg.width, cfg.height)
    assert size == (128, 96) and frames.shape == (3, 3, cfg.height, cfg.width)
    rows = query_cosines(net, frames, 0, (10.0, 7.0), [1, 2])
    with torch.no_grad():
        out = net(torch.from_numpy(frames[0:1]), torch.from_numpy(frames[2:3]), pointmap=False)
    q = out["desc1"][0, 7, 10].numpy()
    d2 = out["desc2"][0].numpy()
    sim = d2 @ q / np.linalg.norm(d2, axis=-1) / np.linalg.norm(q)
    r = rows[1]
    assert r["target"] == 2
    assert r["argmax"] == tuple(int(v) for v in np.unravel_index(np.argmax(sim), sim.shape)[::-1])
    np.testing.assert_allclose([r["score"], r["at_query"]], [sim.max(), sim[7, 10]], rtol=1e-5, atol=1e-6)
    assert all(r["score"] >= r["at_query"] for r in rows)


def test_main_prints_a_row_per_target_and_refuses_bad_input(tmp_path, capsys):
    torch.manual_seed(0)
    ck = tmp_path / "tiny.pth"
    torch.save({"model": build_model(get_config("tiny")).state_dict()}, ck)
    d = frames_dir(tmp_path)
    main(["--checkpoint", str(ck), "--config", "tiny", "--frames", str(d), "--query", "20,30", "--targets", "1,2"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and lines[2].startswith("| 1 |") and lines[3].startswith("| 2 |")
    base = ["--checkpoint", str(ck), "--config", "tiny", "--frames", str(d)]
    with pytest.raises(SystemExit, match="out of range"):
        main(base + ["--query", "20,30", "--targets", "3"])
    with pytest.raises(SystemExit, match="outside"):
        main(base + ["--query", "500,30", "--targets", "1"])
    with pytest.raises(SystemExit, match="expected x,y"):
        main(base + ["--query", "20", "--targets", "1"])
    with pytest.raises(SystemExit, match="no PNG"):
        main(["--checkpoint", str(ck), "--config", "tiny", "--frames", str(tmp_path), "--query", "1,1",
              "--targets", "1"])
