"""FLOP counter: forward hooks on Linear / Conv2d / ConvTranspose2d plus the attention products.

FLOPs = 2 x multiply-accumulates. Runs on the meta device (no weights, no compute), so it is
cheap even for the full model. Elementwise ops (norms, GELU, softmax, RoPE, resize) are not
counted (they are < 1 % of the total).
"""
from __future__ import annotations

import argparse
import json

import torch
import torch.nn as nn

from . import model as M
from .config import NetConfig, get_config


class _Counter:
    def __init__(self):
        self.total = 0

    def linear(self, mod, inp, out):
        x = inp[0]
        rows = x.numel() // x.shape[-1]
        self.total += 2 * rows * mod.in_features * mod.out_features

    def conv(self, mod, inp, out):
        k = mod.kernel_size[0] * mod.kernel_size[1]
        cin = mod.in_channels // mod.groups
        self.total += 2 * out.shape[0] * out.shape[1] * out.shape[2] * out.shape[3] * cin * k

    def deconv(self, mod, inp, out):
        x = inp[0]
        k = mod.kernel_size[0] * mod.kernel_size[1]
        self.total += 2 * x.shape[0] * x.shape[2] * x.shape[3] * mod.in_channels * (mod.out_channels // mod.groups) * k


def _count(module: nn.Module, fn) -> int:
    c = _Counter()
    handles = []
    for m in module.modules():
        if isinstance(m, nn.Linear):
            handles.append(m.register_forward_hook(c.linear))
        elif isinstance(m, nn.ConvTranspose2d):
            handles.append(m.register_forward_hook(c.deconv))
        elif isinstance(m, nn.Conv2d):
            handles.append(m.register_forward_hook(c.conv))
    orig = M._attend

    def attend(q, k, v, scale):
        B, H, Nq, D = q.shape
        Nk = k.shape[2]
        c.total += 2 * B * H * Nq * Nk * D * 2  # q k^T and attn v
        return orig(q, k, v, scale)

    M._attend = attend
    try:
        with torch.no_grad():
            fn()
    finally:
        M._attend = orig
        for h in handles:
            h.remove()
    return c.total


def count_flops(cfg: NetConfig) -> dict:
    """FLOPs of each part for one image pair at cfg's input size, batch 1."""
    net = M.build_model(cfg, device="meta")
    net.reset_rope(device="meta")
    n, gh, gw = cfg.num_tokens, *cfg.grid
    img = torch.empty(1, 3, cfg.height, cfg.width, device="meta")
    f = torch.empty(1, n, cfg.enc_dim, device="meta")
    out = {}
    out["encoder_per_image"] = _count(net, lambda: net.encode(img))
    out["decoder_both_views"] = _count(net, lambda: net.decode(f, f))
    dl, _ = net.decode(f, f)
    h = net.downstream_head1
    out["desc_head_per_view"] = _count(h.head_local_features, lambda: h.local(dl[0], dl[-1]))
    out["vis_head_per_view"] = _count(h.head_vis, lambda: h.local(dl[0], dl[-1])) if cfg.has_vis else 0
    out["dpt_head_per_view"] = _count(h.dpt, lambda: h.pointmap(net.hooks(dl)))
    out["pair_total"] = (
        2 * out["encoder_per_image"]
        + out["decoder_both_views"]
        + 2 * (out["desc_head_per_view"] + out["vis_head_per_view"] + out["dpt_head_per_view"])
    )
    # Tracking cost per target frame (query frame's encoding cached, target encoded once):
    # 2D: decoder + desc heads of both views + visibility head of the query view.
    dec2d = out["decoder_both_views"] + 2 * out["desc_head_per_view"] + out["vis_head_per_view"]
    out["per_target_frame_decoder_heads_2d"] = dec2d
    out["per_target_frame_2d"] = dec2d + out["encoder_per_image"]
    out["per_target_frame_3d"] = out["per_target_frame_2d"] + 2 * out["dpt_head_per_view"]
    return out


def param_counts(cfg: NetConfig) -> dict:
    net = M.build_model(cfg, device="meta")
    enc = sum(p.numel() for n, p in net.named_parameters() if n.startswith(("patch_embed", "enc_")))
    dec = sum(p.numel() for n, p in net.named_parameters() if n.startswith(("decoder_embed", "dec_")))
    h = net.downstream_head1
    return {
        "total": M.count_params(net),
        "encoder": enc,
        "decoders": dec,
        "dpt_head_per_view": M.count_params(h.dpt),
        "desc_head_per_view": M.count_params(h.head_local_features),
        "vis_head_per_view": M.count_params(h.head_vis) if cfg.has_vis else 0,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(prog="pointst3r_net flops")
    ap.add_argument("--config", default="small", choices=["small", "full", "tiny"])
    ap.add_argument("--no-vis", action="store_true")
    a = ap.parse_args(argv)
    cfg = get_config(a.config, has_vis=not a.no_vis)
    res = {"config": a.config, "input": f"{cfg.width}x{cfg.height}", "params": param_counts(cfg),
           "gflops": {k: round(v / 1e9, 3) for k, v in count_flops(cfg).items()}}
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
