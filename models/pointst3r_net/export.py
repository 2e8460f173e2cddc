"""Export a model bundle: model.json + ONNX graphs (opset 17, weights as external data).

Graphs (batch 1, fixed input size):
  encoder.onnx   image [1,3,H,W] (normalised)          -> tokens [1,N,De] (after enc_norm)
  decoder.onnx   tokens1, tokens2 [1,N,De]             -> desc1 [1,H,W,24], desc_conf1 [1,H,W],
                                                          (vis1 [1,H,W]), desc2, desc_conf2, (vis2),
                                                          hooks1, hooks2 [1,3,N,Dd]
  pointmap.onnx  tokens1, tokens2, hooks1, hooks2      -> pts3d1 [1,H,W,3], conf1 [1,H,W],
                                                          pts3d2 [1,H,W,3] (view 1 frame), conf2
hooksV stacks view V's decoder token maps at DPT hooks [L/2, 3L/4, L] (the last after dec_norm);
the DPT's hook 0 is the encoder output, i.e. tokensV itself.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import torch
import torch.nn as nn

from . import __version__
from .config import NetConfig, get_config
from .model import PointSt3RNet, build_model

OPSET = 17
NORMALISATION = "(rgb/255-0.5)/0.5"


class EncoderGraph(nn.Module):
    def __init__(self, net: PointSt3RNet):
        super().__init__()
        self.net = net

    def forward(self, image):
        return self.net.encode(image)


class DecoderGraph(nn.Module):
    """While tracing for ONNX the heads run `Head.local_export` (the same values, expressed to
    run faster under tract); run eagerly, as the parity references do, they run the training
    code's `Head.local`, so parity compares the exported form against the original."""

    def __init__(self, net: PointSt3RNet):
        super().__init__()
        self.net = net

    def forward(self, tokens1, tokens2):
        net = self.net
        d1, d2 = net.decode(tokens1, tokens2)
        outs = []
        for head, dl in ((net.downstream_head1, d1), (net.downstream_head2, d2)):
            local = head.local_export if torch.onnx.is_in_onnx_export() else head.local
            desc, desc_conf, vis = local(dl[0], dl[-1])
            outs += [desc, desc_conf] + ([vis] if vis is not None else [])
        hk = net.cfg.hooks[1:]
        outs.append(torch.stack([d1[i] for i in hk], dim=1))
        outs.append(torch.stack([d2[i] for i in hk], dim=1))
        return tuple(outs)


class PointmapGraph(nn.Module):
    def __init__(self, net: PointSt3RNet):
        super().__init__()
        self.net = net

    def forward(self, tokens1, tokens2, hooks1, hooks2):
        net = self.net
        p1, c1 = net.downstream_head1.pointmap([tokens1, hooks1[:, 0], hooks1[:, 1], hooks1[:, 2]], onnx_friendly=True)
        p2, c2 = net.downstream_head2.pointmap([tokens2, hooks2[:, 0], hooks2[:, 1], hooks2[:, 2]], onnx_friendly=True)
        return p1, c1, p2, c2


def graph_specs(cfg: NetConfig) -> dict:
    H, W, N, De, Dd, D = cfg.height, cfg.width, cfg.num_tokens, cfg.enc_dim, cfg.dec_dim, cfg.local_feat_dim
    nh = len(cfg.hooks) - 1
    dec_out = []
    for v in (1, 2):
        dec_out += [(f"desc{v}", [1, H, W, D]), (f"desc_conf{v}", [1, H, W])]
        if cfg.has_vis:
            dec_out.append((f"vis{v}", [1, H, W]))
    dec_out += [("hooks1", [1, nh, N, Dd]), ("hooks2", [1, nh, N, Dd])]
    return {
        "encoder": {"inputs": [("image", [1, 3, H, W])], "outputs": [("tokens", [1, N, De])]},
        "decoder": {"inputs": [("tokens1", [1, N, De]), ("tokens2", [1, N, De])], "outputs": dec_out},
        "pointmap": {
            "inputs": [("tokens1", [1, N, De]), ("tokens2", [1, N, De]), ("hooks1", [1, nh, N, Dd]), ("hooks2", [1, nh, N, Dd])],
            "outputs": [("pts3d1", [1, H, W, 3]), ("conf1", [1, H, W]), ("pts3d2", [1, H, W, 3]), ("conf2", [1, H, W])],
        },
    }


GRAPH_PURPOSE = {
    "encoder": "once per frame (cache the tokens)",
    "decoder": "once per (query frame, target frame) pair: descriptors, descriptor confidences, visibility logits, DPT hook maps",
    "pointmap": "only for 3D tracks: DPT heads on the encoder tokens and decoder hook maps",
}


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _export_one(module: nn.Module, example: tuple, spec: dict, out_dir: Path, name: str) -> dict:
    import onnx

    onnx_name = f"{name}.onnx"
    data_name = f"{name}.onnx.data"
    in_names = [n for n, _ in spec["inputs"]]
    out_names = [n for n, _ in spec["outputs"]]
    with tempfile.TemporaryDirectory(dir=out_dir) as td:
        tmp = Path(td) / onnx_name
        with torch.no_grad():
            torch.onnx.export(
                module, example, str(tmp), input_names=in_names, output_names=out_names,
                opset_version=OPSET, do_constant_folding=True, dynamo=False,
            )
        m = onnx.load(str(tmp), load_external_data=True)
    m.producer_name = "pointst3r_net"
    m.producer_version = __version__
    for p in (out_dir / onnx_name, out_dir / data_name):
        if p.exists():
            p.unlink()
    onnx.save_model(m, str(out_dir / onnx_name), save_as_external_data=True, all_tensors_to_one_file=True,
                    location=data_name, size_threshold=1024, convert_attribute=True)
    del m
    onnx.checker.check_model(str(out_dir / onnx_name))
    files = [onnx_name] + ([data_name] if (out_dir / data_name).exists() else [])
    return {
        "file": onnx_name,
        "data": data_name if data_name in files else None,
        "purpose": GRAPH_PURPOSE[name],
        "inputs": [{"name": n, "shape": s, "dtype": "float32"} for n, s in spec["inputs"]],
        "outputs": [{"name": n, "shape": s, "dtype": "float32"} for n, s in spec["outputs"]],
    }


def export_bundle(net: PointSt3RNet, out_dir, *, name: str | None = None, source: dict | None = None,
                  graphs=("encoder", "decoder", "pointmap")) -> dict:
    cfg = net.cfg
    net = net.eval()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    specs = graph_specs(cfg)
    H, W, N = cfg.height, cfg.width, cfg.num_tokens
    g = torch.Generator().manual_seed(0)
    img = torch.rand(1, 3, H, W, generator=g) * 2 - 1
    with torch.no_grad():
        t1 = net.encode(img)
        t2 = net.encode(img.flip(-1))
        hk = DecoderGraph(net)(t1, t2)[-2:]
    modules = {
        "encoder": (EncoderGraph(net), (img,)),
        "decoder": (DecoderGraph(net), (t1, t2)),
        "pointmap": (PointmapGraph(net), (t1, t2, hk[0], hk[1])),
    }
    meta_graphs = {}
    for gname in graphs:
        mod, ex = modules[gname]
        meta_graphs[gname] = _export_one(mod, ex, specs[gname], out_dir, gname)
    # Only the graphs and their weights: other files in the folder (a model card, a loss
    # curve) are not part of the bundle and may change without invalidating it.
    files = {}
    for g in meta_graphs.values():
        for f in (g["file"], g["data"]):
            if f is not None:
                p = out_dir / f
                files[f] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
    meta = {
        "format": "pointst3r-bundle",
        "version": 1,
        "name": name or f"pointst3r-{cfg.name}-fp32",
        "architecture": "mast3r-catmlp+dpt" + ("+vis" if cfg.has_vis else ""),
        "config": cfg.to_dict(),
        "input": {
            "width": W, "height": H, "channels": 3, "layout": "NCHW", "color": "RGB",
            "normalisation": NORMALISATION, "mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5],
        },
        "patch": cfg.patch,
        "grid": {"rows": cfg.grid[0], "cols": cfg.grid[1], "tokens": N},
        "desc_dim": cfg.local_feat_dim,
        "has_vis": cfg.has_vis,
        "outputs_layout": "NHWC (desc [1,H,W,D], pts3d [1,H,W,3]); maps [1,H,W]; pixel (row i, col j) at index [0,i,j]",
        "postprocess": cfg.postprocess_text(),
        "precision": "fp32",
        "opset": OPSET,
        "graphs": meta_graphs,
        "files": files,
        "source": source or {"checkpoint": None, "note": "random initialisation"},
        "exporter": f"pointst3r_net {__version__}, torch {torch.__version__}",
    }
    # Last and atomically: a folder without model.json is not a bundle (an interrupted export).
    tmp = out_dir / "model.json.partial"
    with open(tmp, "w") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, out_dir / "model.json")
    return meta


def verify_bundle(bundle_dir) -> dict:
    """Check every file's sha256 against model.json. Returns the metadata."""
    bundle_dir = Path(bundle_dir)
    meta = json.loads((bundle_dir / "model.json").read_text())
    for f, info in meta["files"].items():
        got = sha256_file(bundle_dir / f)
        if got != info["sha256"]:
            raise ValueError(f"{bundle_dir / f}: sha256 {got} != model.json's {info['sha256']}")
    return meta


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m pointst3r_net export", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, choices=["small", "full", "tiny"])
    ap.add_argument("--checkpoint", help="MASt3R/PointSt3R .pth (official key names) or our training checkpoint")
    ap.add_argument("--out", required=True, help="bundle directory (created)")
    ap.add_argument("--name", help="bundle name in model.json")
    ap.add_argument("--no-vis", action="store_true", help="model without visibility heads (plain MASt3R)")
    ap.add_argument("--seed", type=int, default=0, help="seed for random initialisation (no --checkpoint)")
    ap.add_argument("--init", choices=["random", "train"], default="random",
                    help="without --checkpoint: 'random' draws every weight independently (a stand-in for "
                         "a real checkpoint: view 2's decoder and head differ from view 1's); 'train' is the "
                         "training initialisation (view 2 a copy of view 1, sub-pixel-tied heads)")
    ap.add_argument("--size", help="input WIDTHxHEIGHT instead of the config's (multiples of 16), e.g. 512x288 "
                                   "for 16:9 video with the official 512 checkpoints (trained at 512x384, 512x336, "
                                   "512x288, 512x256, 512x160)")
    ap.add_argument("--graphs", default="encoder,decoder,pointmap")
    ap.add_argument("--force", action="store_true", help="write into a non-empty --out")
    a = ap.parse_args(argv)
    out = Path(a.out)
    if out.exists() and any(out.iterdir()) and not a.force:
        raise SystemExit(f"error: --out {out} is not empty (use --force to overwrite the bundle files)")
    size = {}
    if a.size:
        try:
            w, h = (int(v) for v in a.size.lower().split("x"))
        except ValueError:
            raise SystemExit(f"error: --size {a.size!r}: expected WIDTHxHEIGHT, e.g. 512x288")
        size = {"width": w, "height": h}
    torch.manual_seed(a.seed)
    source = None
    if a.checkpoint:
        from .checkpoint import CheckpointError, load_state_dict_into, model_config_overrides, read_checkpoint

        try:
            sd, args = read_checkpoint(a.checkpoint)
        except CheckpointError as e:
            raise SystemExit(f"error: {e}")
        has_vis = (not a.no_vis) and any(".head_vis." in k for k in sd)
        if "output" in args:
            has_vis = has_vis and args["output"]["vis"]
        try:
            over = model_config_overrides(args) if set(args) - {"config"} else {}
            cfg = get_config(a.config, has_vis=has_vis, **size, **over)
        except (CheckpointError, ValueError) as e:
            raise SystemExit(f"error: {a.checkpoint}: {e}")
        net = build_model(cfg, device="meta")
        try:
            rep = load_state_dict_into(net, sd, args=args)
        except CheckpointError as e:
            raise SystemExit(f"error: {a.checkpoint}: {e}")
        print(rep.summary())
        source = {"checkpoint": os.path.basename(a.checkpoint), "sha256": sha256_file(Path(a.checkpoint)),
                  "output_mode": args.get("output_mode"), "img_size": args.get("img_size"),
                  "patch_embed_cls": args.get("patch_embed_cls")}
    else:
        try:
            cfg = get_config(a.config, has_vis=not a.no_vis, **size)
        except ValueError as e:
            raise SystemExit(f"error: {e}")
        net = build_model(cfg, init=a.init)
        source = {"checkpoint": None, "note": f"random initialisation ({a.init}), seed {a.seed}"}
    meta = export_bundle(net, out, name=a.name, source=source, graphs=tuple(a.graphs.split(",")))
    print(json.dumps({k: meta[k] for k in ("name", "precision", "files")}, indent=2))


if __name__ == "__main__":
    main()
