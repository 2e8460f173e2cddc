"""Parity of an exported bundle (onnxruntime) against the PyTorch model."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from .export import DecoderGraph, PointmapGraph


def ort_session(path: Path, threads: int = 1):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def bundle_parity(net, bundle_dir, seed: int = 0, threads: int = 1) -> dict:
    """Run the three graphs on a random image pair; -> {output: max abs diff} and references."""
    bundle_dir = Path(bundle_dir)
    meta = json.loads((bundle_dir / "model.json").read_text())
    cfg = net.cfg
    g = torch.Generator().manual_seed(seed)
    img1 = torch.rand(1, 3, cfg.height, cfg.width, generator=g) * 2 - 1
    img2 = torch.rand(1, 3, cfg.height, cfg.width, generator=g) * 2 - 1
    diffs, scale = {}, {}
    net = net.eval()
    with torch.no_grad():
        t1, t2 = net.encode(img1), net.encode(img2)
        dec = DecoderGraph(net)(t1, t2)
        pm = PointmapGraph(net)(t1, t2, dec[-2], dec[-1])
    ref = {"tokens1": t1, "tokens2": t2}
    dnames = [o["name"] for o in meta["graphs"]["decoder"]["outputs"]]
    ref.update(dict(zip(dnames, dec)))
    pnames = [o["name"] for o in meta["graphs"]["pointmap"]["outputs"]]
    ref.update(dict(zip(pnames, pm)))

    def cmp(name, got):
        r = ref[name].numpy()
        diffs[name] = float(np.max(np.abs(r - got)))
        scale[name] = float(np.max(np.abs(r)))

    enc = ort_session(bundle_dir / meta["graphs"]["encoder"]["file"], threads)
    o1 = enc.run(None, {"image": img1.numpy()})[0]
    o2 = enc.run(None, {"image": img2.numpy()})[0]
    del enc
    cmp("tokens1", o1)
    cmp("tokens2", o2)
    # feed the torch tokens downstream so each graph is checked on its own
    decs = ort_session(bundle_dir / meta["graphs"]["decoder"]["file"], threads)
    outs = decs.run(None, {"tokens1": t1.numpy(), "tokens2": t2.numpy()})
    del decs
    for n, o in zip(dnames, outs):
        cmp(n, o)
    pms = ort_session(bundle_dir / meta["graphs"]["pointmap"]["file"], threads)
    outs = pms.run(None, {"tokens1": t1.numpy(), "tokens2": t2.numpy(),
                          "hooks1": dec[-2].numpy(), "hooks2": dec[-1].numpy()})
    del pms
    for n, o in zip(pnames, outs):
        cmp(n, o)
    return {"max_abs_diff": diffs, "max_abs_ref": scale}
