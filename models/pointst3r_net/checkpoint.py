"""Load MASt3R / PointSt3R state dicts by key name into PointSt3RNet.

Accepts ``ckpt['model']`` (official and our training checkpoints) or a bare state dict; both DPT
key aliases ``scratch.layer{1..4}_rn`` and ``scratch.layer_rn.{0..3}``; ignores ``mask_token``
(CroCo pre-training); visibility heads optional (MASt3R has none, PointSt3R-vis has them).
A shape mismatch is refused with the key and both shapes named.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import torch

from .config import NetConfig, parse_output_mode

IGNORED_KEYS = ("mask_token",)
_LAYER_RN_ALIAS = re.compile(r"^(downstream_head[12]\.dpt\.scratch\.)layer_rn\.([0-3])\.(.+)$")


class CheckpointError(ValueError):
    pass


@dataclass
class LoadReport:
    loaded: int = 0
    missing: list = field(default_factory=list)  # model keys absent from the checkpoint
    unexpected: list = field(default_factory=list)  # checkpoint keys the model does not have
    ignored: list = field(default_factory=list)  # known-unused keys (mask_token)
    aliased: list = field(default_factory=list)  # scratch.layer_rn.i keys mapped to layer{i+1}_rn
    vis_loaded: bool = False
    args: dict = field(default_factory=dict)  # parsed constructor arguments, if the file had them

    def summary(self) -> str:
        lines = [f"loaded {self.loaded} tensors; vis heads {'loaded' if self.vis_loaded else 'NOT in checkpoint'}"]
        if self.missing:
            lines.append(f"missing ({len(self.missing)}): " + ", ".join(self.missing[:8]) + (" ..." if len(self.missing) > 8 else ""))
        if self.unexpected:
            lines.append(f"unexpected ({len(self.unexpected)}): " + ", ".join(self.unexpected[:8]) + (" ..." if len(self.unexpected) > 8 else ""))
        if self.ignored:
            lines.append("ignored: " + ", ".join(self.ignored))
        return "\n".join(lines)


def parse_model_args(s: str) -> dict:
    """Parse the constructor string ``ckpt['args'].model`` ("AsymmetricMASt3R(pos_embed='RoPE100', ...)")."""
    out = {}
    for key in ("enc_embed_dim", "enc_depth", "enc_num_heads", "dec_embed_dim", "dec_depth", "dec_num_heads"):
        m = re.search(rf"\b{key}\s*=\s*(\d+)", s)
        if m:
            out[key] = int(m.group(1))
    for key in ("output_mode", "head_type", "pos_embed", "patch_embed_cls"):
        m = re.search(rf"\b{key}\s*=\s*['\"]([^'\"]+)['\"]", s)
        if m:
            out[key] = m.group(1)
    m = re.search(r"\bimg_size\s*=\s*\((\d+)\s*,\s*(\d+)\)", s)
    if m:
        out["img_size"] = (int(m.group(1)), int(m.group(2)))
    if "output_mode" in out:
        out["output"] = parse_output_mode(out["output_mode"])
    return out


def read_checkpoint(path) -> tuple[dict, dict]:
    """-> (state dict, parsed args). Handles {'model': sd, 'args': ...} and bare state dicts."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path}: no such file")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:
        # official checkpoints pickle an argparse.Namespace: needs weights_only=False (trusted files only)
        obj = torch.load(path, map_location="cpu", weights_only=False)
    args = {}
    if isinstance(obj, dict) and "model" in obj and isinstance(obj["model"], dict):
        sd = obj["model"]
        a = obj.get("args")
        model_str = getattr(a, "model", None) if a is not None else None
        if isinstance(a, dict):
            model_str = a.get("model")
        if isinstance(model_str, str):
            args = parse_model_args(model_str)
        if isinstance(obj.get("config"), dict):
            args["config"] = obj["config"]
    elif isinstance(obj, dict) and all(isinstance(v, torch.Tensor) for v in obj.values()):
        sd = obj
    else:
        raise CheckpointError(f"checkpoint {path}: expected a state dict or a dict with key 'model'")
    return sd, args


def normalise_keys(sd: dict) -> tuple[dict, list, list]:
    """Strip 'module.', map the layer_rn alias, drop ignored keys. -> (sd, aliased, ignored)."""
    out, aliased, ignored = {}, [], []
    alias_vals = {}
    for k, v in sd.items():
        if k.startswith("module."):
            k = k[len("module."):]
        if k in IGNORED_KEYS:
            ignored.append(k)
            continue
        m = _LAYER_RN_ALIAS.match(k)
        if m:
            canon = f"{m.group(1)}layer{int(m.group(2)) + 1}_rn.{m.group(3)}"
            alias_vals[canon] = (k, v)
            continue
        out[k] = v
    for canon, (k, v) in alias_vals.items():
        if canon in out:
            if out[canon].shape != v.shape:
                raise CheckpointError(
                    f"checkpoint: alias {k} has shape {tuple(v.shape)} but {canon} has {tuple(out[canon].shape)}"
                )
        else:
            out[canon] = v
            aliased.append(k)
    return out, aliased, ignored


def check_args_against_config(args: dict, cfg: NetConfig) -> None:
    pairs = [("enc_embed_dim", cfg.enc_dim), ("enc_depth", cfg.enc_depth), ("enc_num_heads", cfg.enc_heads),
             ("dec_embed_dim", cfg.dec_dim), ("dec_depth", cfg.dec_depth), ("dec_num_heads", cfg.dec_heads)]
    for key, want in pairs:
        if key in args and args[key] != want:
            raise CheckpointError(f"checkpoint args {key}={args[key]} but config {cfg.name!r} has {want}")
    out = args.get("output")
    if out and out["desc_dim"] != cfg.local_feat_dim:
        raise CheckpointError(f"checkpoint output_mode {args['output_mode']!r}: desc dim {out['desc_dim']} != {cfg.local_feat_dim}")


def load_state_dict_into(model: torch.nn.Module, sd: dict, *, strict: bool = True, args: dict | None = None) -> LoadReport:
    """Copy tensors by key name. Raises CheckpointError on shape mismatch, and (strict) on missing
    keys other than the visibility heads, which stay as initialised when absent."""
    sd, aliased, ignored = normalise_keys(sd)
    if args:
        check_args_against_config(args, model.cfg)
    own = model.state_dict()
    rep = LoadReport(aliased=aliased, ignored=ignored, args=dict(args or {}))
    for k, v in sd.items():
        if k not in own:
            rep.unexpected.append(k)
            continue
        if tuple(own[k].shape) != tuple(v.shape):
            raise CheckpointError(
                f"shape mismatch for {k}: checkpoint has {tuple(v.shape)}, model expects {tuple(own[k].shape)}"
            )
    rep.missing = [k for k in own if k not in sd]
    hard_missing = [k for k in rep.missing if ".head_vis." not in k]
    if strict and hard_missing:
        raise CheckpointError(
            f"checkpoint lacks {len(hard_missing)} model keys, e.g. " + ", ".join(hard_missing[:5])
        )
    rep.vis_loaded = model.cfg.has_vis and not any(".head_vis." in k for k in rep.missing)
    to_load = {k: v for k, v in sd.items() if k in own}
    meta = any(p.is_meta for p in model.parameters())
    if meta:
        if rep.missing:
            raise CheckpointError("a meta-device model needs every key: missing " + ", ".join(rep.missing[:5]))
        model.load_state_dict(to_load, strict=False, assign=True)
        model.reset_rope(device="cpu")
    else:
        with torch.no_grad():
            for k, v in to_load.items():
                own[k].copy_(v)
    rep.loaded = len(to_load)
    return rep


def load_checkpoint(model: torch.nn.Module, path, *, strict: bool = True) -> LoadReport:
    sd, args = read_checkpoint(path)
    return load_state_dict_into(model, sd, strict=strict, args=args)


def official_state_dict(model: torch.nn.Module, *, layer_rn_alias: bool = True, mask_token: bool = True) -> dict:
    """State dict under the official key names (with the scratch.layer_rn alias and mask_token)."""
    sd = dict(model.state_dict())
    if layer_rn_alias:
        for k in list(sd):
            m = re.match(r"^(downstream_head[12]\.dpt\.scratch\.)layer([1-4])_rn\.(.+)$", k)
            if m:
                sd[f"{m.group(1)}layer_rn.{int(m.group(2)) - 1}.{m.group(3)}"] = sd[k]
    if mask_token:
        sd["mask_token"] = torch.zeros(1, 1, model.cfg.dec_dim)
    return sd


def model_args_string(cfg: NetConfig) -> str:
    """A constructor string in the official style (for ckpt['args'].model)."""
    return (
        f"AsymmetricMASt3R(pos_embed='RoPE{int(cfg.rope_freq)}', patch_embed_cls='PatchEmbedDust3R', "
        f"img_size=({cfg.width}, {cfg.width}), head_type='catmlp+dpt', output_mode='{cfg.output_mode}', "
        f"depth_mode=('exp', -inf, inf), conf_mode=('exp', 1, inf), enc_embed_dim={cfg.enc_dim}, "
        f"enc_depth={cfg.enc_depth}, enc_num_heads={cfg.enc_heads}, dec_embed_dim={cfg.dec_dim}, "
        f"dec_depth={cfg.dec_depth}, dec_num_heads={cfg.dec_heads}, two_confs=True, desc_conf_mode=('exp', 0, inf))"
    )
