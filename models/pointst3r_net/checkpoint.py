"""Load MASt3R / PointSt3R state dicts by key name into PointSt3RNet.

Accepts ``ckpt['model']`` (official and our training checkpoints) or a bare state dict; both DPT
key aliases ``scratch.layer{1..4}_rn`` and ``scratch.layer_rn.{0..3}``; ignores ``mask_token``
(CroCo pre-training); visibility heads optional (MASt3R has none, PointSt3R-vis has them).
A shape mismatch is refused with the key and both shapes named.
"""
from __future__ import annotations

import ast
import math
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


# Constructor arguments of AsymmetricMASt3R / AsymmetricCroCo3DStereo / CroCoNet. Each one that
# changes what the network computes is either carried into NetConfig (model_config_overrides)
# or refused with its name; the rest only matter to training or to other input shapes.
_DIM_ARGS = ("enc_embed_dim", "enc_depth", "enc_num_heads", "dec_embed_dim", "dec_depth", "dec_num_heads")
_NO_EFFECT_ARGS = {
    "freeze": "training only (which parameters are frozen)",
    "landscape_only": "portrait inputs only (bundles are landscape)",
}
_KNOWN_ARGS = set(_DIM_ARGS) | set(_NO_EFFECT_ARGS) | {
    "output_mode", "head_type", "pos_embed", "patch_embed_cls", "img_size", "depth_mode", "conf_mode",
    "desc_conf_mode", "two_confs", "patch_size", "mlp_ratio", "norm_im2_in_dec", "desc_mode",
}


def _literal(node, arg):
    """ast.literal_eval that also knows the ``inf`` the official strings use."""
    if isinstance(node, ast.Name) and node.id == "inf":
        return math.inf
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        v = _literal(node.operand, arg)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            return -v if isinstance(node.op, ast.USub) else v
    if isinstance(node, (ast.Tuple, ast.List)):
        return tuple(_literal(e, arg) for e in node.elts)
    if isinstance(node, ast.Constant) and isinstance(node.value, (int, float, str, bool, type(None))):
        return node.value
    raise CheckpointError(f"model argument {arg}: cannot read the value {ast.unparse(node)!r}")


def parse_model_args(s: str) -> dict:
    """Parse the constructor string ``ckpt['args'].model``, e.g. "AsymmetricMASt3R(pos_embed=
    'RoPE100', ..., desc_conf_mode=('exp', 0, inf))", into {argument: value} (tuples stay tuples,
    ``inf`` is math.inf), with "output" = parse_output_mode(output_mode) added."""
    try:
        tree = ast.parse(s.strip(), mode="eval").body
    except SyntaxError as e:
        raise CheckpointError(f"model string {s!r} is not a constructor call: {e.msg}") from None
    if not isinstance(tree, ast.Call):
        raise CheckpointError(f"model string {s!r} is not a constructor call")
    if tree.args:
        raise CheckpointError(f"model string {s!r}: positional arguments are not understood")
    out = {"class": ast.unparse(tree.func)}
    for kw in tree.keywords:
        if kw.arg is None:
            raise CheckpointError(f"model string {s!r}: **kwargs are not understood")
        out[kw.arg] = _literal(kw.value, kw.arg)
    if "output_mode" in out:
        try:
            out["output"] = parse_output_mode(out["output_mode"])
        except ValueError as e:
            raise CheckpointError(f"model argument output_mode: {e}") from None
    return out


def _conf_mode(args: dict, key: str, default) -> tuple:
    v = args.get(key, default)
    ok = (isinstance(v, tuple) and len(v) == 3 and v[0] in ("exp", "sigmoid")
          and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v[1:]))
    if not ok or not v[1] < v[2] or math.isinf(v[1]) or (v[0] == "sigmoid" and math.isinf(v[2])):
        raise CheckpointError(
            f"model argument {key}={v!r} is not supported: expected ('exp', vmin, vmax) or "
            f"('sigmoid', vmin, vmax) with a finite vmin < vmax")
    return (v[0], float(v[1]), float(v[2]))


def model_config_overrides(args: dict) -> dict:
    """NetConfig fields from the parsed constructor arguments: every argument that changes what
    the network computes is honoured here or refused (CheckpointError naming it). Sizes (dims,
    depths, heads, descriptor width) are checked against the chosen config by
    check_args_against_config."""
    unknown = sorted(k for k in args if k not in _KNOWN_ARGS | {"class", "output", "config"})
    if unknown:
        raise CheckpointError(
            f"model argument{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} not understood: "
            "refusing to guess what the network computes")
    over = {}
    pe = args.get("pos_embed", "RoPE100")
    m = re.fullmatch(r"RoPE(\d+(?:\.\d+)?)", str(pe))
    if not m:
        raise CheckpointError(
            f"model argument pos_embed={pe!r} is not supported: only RoPE2D ('RoPE<freq>', e.g. 'RoPE100')")
    over["rope_freq"] = float(m.group(1))
    pec = args.get("patch_embed_cls", "PatchEmbedDust3R")
    if pec not in ("PatchEmbedDust3R", "ManyAR_PatchEmbed"):
        raise CheckpointError(
            f"model argument patch_embed_cls={pec!r} is not supported: 'PatchEmbedDust3R' or "
            "'ManyAR_PatchEmbed' (the same for landscape inputs)")
    ht = args.get("head_type", "catmlp+dpt")
    if ht != "catmlp+dpt":
        raise CheckpointError(
            f"model argument head_type={ht!r} is not supported: only MASt3R's 'catmlp+dpt' (pointmap and "
            "descriptor heads; DUSt3R's 'dpt' / 'linear' heads give no descriptors to match)")
    dm = args.get("depth_mode", ("exp", -math.inf, math.inf))
    if not (isinstance(dm, tuple) and len(dm) == 3 and dm[0] in ("exp", "square", "linear")
            and dm[1] == -math.inf and dm[2] == math.inf):
        raise CheckpointError(
            f"model argument depth_mode={dm!r} is not supported: ('exp' | 'square' | 'linear', -inf, inf)")
    over["depth_mode"] = dm[0]
    over["conf_mode"] = _conf_mode(args, "conf_mode", ("exp", 1, math.inf))
    # The official head: desc_conf_mode left out means conf_mode (1 + exp with the defaults).
    over["desc_conf_mode"] = _conf_mode(args, "desc_conf_mode", over["conf_mode"]) \
        if "desc_conf_mode" in args else over["conf_mode"]
    if args.get("two_confs", False) is not True:
        raise CheckpointError(
            f"model argument two_confs={args.get('two_confs', False)!r} is not supported: the descriptor "
            "head must have its own confidence channel (two_confs=True, as every MASt3R checkpoint)")
    for key, want in (("patch_size", 16), ("mlp_ratio", 4), ("norm_im2_in_dec", True), ("desc_mode", "norm")):
        if key in args and args[key] != want:
            raise CheckpointError(f"model argument {key}={args[key]!r} is not supported: only {want!r}")
    if "img_size" in args:
        v = args["img_size"]
        if isinstance(v, int) and not isinstance(v, bool):
            v = (v, v)
        if not (isinstance(v, tuple) and len(v) == 2 and all(isinstance(x, int) and x > 0 for x in v)):
            raise CheckpointError(f"model argument img_size={args['img_size']!r}: expected (height, width)")
        args["img_size"] = v
    return over


def check_export_size(args: dict, cfg: NetConfig) -> None:
    """An input larger than the checkpoint's img_size (its largest training size) is refused."""
    v = args.get("img_size")
    if v is not None and (cfg.height > v[0] or cfg.width > v[1]):
        raise CheckpointError(
            f"model argument img_size={v}: the checkpoint was made for inputs up to {v[1]}x{v[0]}, "
            f"the bundle would be {cfg.width}x{cfg.height}")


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
    """The parsed constructor arguments against the model they load into: sizes, then every
    computation-changing argument (model_config_overrides), then the input size (img_size)."""
    pairs = [("enc_embed_dim", cfg.enc_dim), ("enc_depth", cfg.enc_depth), ("enc_num_heads", cfg.enc_heads),
             ("dec_embed_dim", cfg.dec_dim), ("dec_depth", cfg.dec_depth), ("dec_num_heads", cfg.dec_heads)]
    for key, want in pairs:
        if key in args and args[key] != want:
            raise CheckpointError(f"checkpoint args {key}={args[key]} but config {cfg.name!r} has {want}")
    out = args.get("output")
    if out and out["desc_dim"] != cfg.local_feat_dim:
        raise CheckpointError(f"checkpoint output_mode {args['output_mode']!r}: desc dim {out['desc_dim']} != {cfg.local_feat_dim}")
    if set(args) - {"config"}:
        over = model_config_overrides(args)
        for key, want in over.items():
            if getattr(cfg, key) != want:
                raise CheckpointError(f"checkpoint args give {key}={want!r} but config {cfg.name!r} has "
                                      f"{getattr(cfg, key)!r} (build the config with model_config_overrides)")
        check_export_size(args, cfg)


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
    # Every tensor in the model's own dtype: the meta path below assigns the checkpoint's tensors
    # as they are, so fp16 weights (`half`, a run carried between machines) would make an fp16
    # model that fp32 inputs cannot run through (the copy_ path converts by itself).
    to_load = {k: v.to(own[k].dtype) if v.is_floating_point() and own[k].is_floating_point() else v
               for k, v in sd.items() if k in own}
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
        f"depth_mode=('{cfg.depth_mode}', -inf, inf), conf_mode={_mode_text(cfg.conf_mode)}, enc_embed_dim={cfg.enc_dim}, "
        f"enc_depth={cfg.enc_depth}, enc_num_heads={cfg.enc_heads}, dec_embed_dim={cfg.dec_dim}, "
        f"dec_depth={cfg.dec_depth}, dec_num_heads={cfg.dec_heads}, two_confs=True, "
        f"desc_conf_mode={_mode_text(cfg.desc_conf_mode)})"
    )


def _mode_text(mode) -> str:
    kind, vmin, vmax = mode
    num = lambda x: "inf" if x == math.inf else ("-inf" if x == -math.inf else f"{x:g}")  # noqa: E731
    return f"('{kind}', {num(vmin)}, {num(vmax)})"


def write_half(src, dst) -> tuple[int, int]:
    """Writes checkpoint `src`'s weights as fp16 to `dst` (a new file): the form a training run's
    weights are carried between machines in (committed, half the bytes; `train --init` loads it
    back into fp32 parameters). Keeps 'args' and 'config'; notes the source. Refuses an existing
    `dst`, a file that is not a checkpoint, and weights fp16 cannot hold (non-finite, or beyond
    its range). Returns (tensors, bytes written)."""
    src, dst = Path(src), Path(dst)
    if dst.exists():
        raise CheckpointError(f"{dst}: exists; choose another output")
    if not src.is_file():
        raise CheckpointError(f"checkpoint {src}: no such file")
    try:
        obj = torch.load(src, map_location="cpu", weights_only=True)
    except Exception as e:  # a pickle that is not a plain checkpoint, or a corrupt file
        raise CheckpointError(f"checkpoint {src}: cannot be read as a weights-only checkpoint ({e})") from e
    if isinstance(obj, dict) and isinstance(obj.get("model"), dict):
        sd, extra = obj["model"], {k: obj[k] for k in ("args", "config") if k in obj}
    elif isinstance(obj, dict) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        sd, extra = obj, {}
    else:
        raise CheckpointError(f"checkpoint {src}: expected a state dict or a dict with key 'model'")
    half = {}
    top = torch.finfo(torch.float16).max
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor):
            raise CheckpointError(f"checkpoint {src}: entry {k} is not a tensor")
        if v.is_floating_point():
            if not torch.isfinite(v).all():
                raise CheckpointError(f"checkpoint {src}: tensor {k} holds NaN or infinity")
            if v.numel() and v.abs().max().item() > top:
                raise CheckpointError(f"checkpoint {src}: tensor {k} exceeds fp16's range ({top:g})")
            v = v.to(torch.float16)
        half[k] = v.contiguous()
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_suffix(dst.suffix + ".tmp")
    torch.save({"model": half, **extra, "source": {"checkpoint": src.name, "precision": "fp16"}}, tmp)
    tmp.replace(dst)
    return len(half), dst.stat().st_size


def half_main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(prog="python -m pointst3r_net half",
                                 description="checkpoint -> fp16 weights (to commit a run's output; "
                                             "train --init reads it back)")
    ap.add_argument("--checkpoint", required=True, help="a training snapshot, ema_<step>.pth or any checkpoint")
    ap.add_argument("--out", required=True, help="file to write; refused if it exists")
    a = ap.parse_args(argv)
    try:
        n, size = write_half(a.checkpoint, a.out)
    except CheckpointError as e:
        raise SystemExit(f"error: {e}")
    print(f"wrote {a.out}: {n} tensors, {size / 2**20:.1f} MiB")
