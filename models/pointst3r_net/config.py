"""Network configurations (sizes) for the PointSt3R / MASt3R architecture."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

INF = math.inf


@dataclass(frozen=True)
class NetConfig:
    name: str
    width: int  # input width (pixels)
    height: int  # input height (pixels)
    patch: int = 16
    enc_dim: int = 1024
    enc_depth: int = 24
    enc_heads: int = 16
    dec_dim: int = 768
    dec_depth: int = 12
    dec_heads: int = 12
    mlp_ratio: float = 4.0
    local_feat_dim: int = 24
    # hidden width of the local-feature / visibility MLPs = factor * (enc_dim + dec_dim)
    local_hidden_factor: float = 4.0
    dpt_layer_dims: tuple = (96, 192, 384, 768)
    dpt_feature_dim: int = 256
    dpt_last_dim: int = 128
    has_vis: bool = True
    rope_freq: float = 100.0
    ln_eps: float = 1e-6
    # Output post-processing, as the official constructor arguments name it (see
    # checkpoint.model_config_overrides): pts3d = xyz/|xyz| * f(|xyz|) with f from depth_mode
    # ('exp': expm1, 'square': d^2, 'linear': xyz as is); the confidences are
    # (kind, vmin, vmax): 'exp' -> vmin + min(exp(x), vmax - vmin), 'sigmoid' ->
    # vmin + (vmax - vmin) * sigmoid(x).
    depth_mode: str = "exp"
    conf_mode: tuple = ("exp", 1.0, INF)
    desc_conf_mode: tuple = ("exp", 0.0, INF)

    @property
    def grid(self) -> tuple[int, int]:
        """Token grid (rows, cols)."""
        return self.height // self.patch, self.width // self.patch

    @property
    def num_tokens(self) -> int:
        h, w = self.grid
        return h * w

    @property
    def hooks(self) -> list[int]:
        d = self.dec_depth
        return [0, d * 2 // 4, d * 3 // 4, d]

    @property
    def local_hidden(self) -> int:
        return int(self.local_hidden_factor * (self.enc_dim + self.dec_dim))

    @property
    def output_mode(self) -> str:
        return f"pts3d+desc{self.local_feat_dim}" + ("+vis" if self.has_vis else "")

    def validate(self) -> None:
        if self.width % self.patch or self.height % self.patch:
            raise ValueError(f"input {self.width}x{self.height} is not a multiple of patch {self.patch}")
        for dim, heads, what in ((self.enc_dim, self.enc_heads, "enc"), (self.dec_dim, self.dec_heads, "dec")):
            if dim % heads:
                raise ValueError(f"{what}_dim {dim} not divisible by {what}_heads {heads}")
            if (dim // heads) % 4:
                raise ValueError(f"{what} head dim {dim // heads} must be a multiple of 4 for RoPE2D")
        if self.dec_depth < 4:
            raise ValueError("dec_depth must be >= 4 (DPT hooks at depth*2/4, depth*3/4, depth)")
        if self.depth_mode not in ("exp", "square", "linear"):
            raise ValueError(f"depth_mode {self.depth_mode!r}: expected 'exp', 'square' or 'linear'")
        for what, (kind, vmin, vmax) in (("conf_mode", self.conf_mode), ("desc_conf_mode", self.desc_conf_mode)):
            if kind not in ("exp", "sigmoid") or not vmin < vmax or math.isinf(vmin):
                raise ValueError(f"{what} {(kind, vmin, vmax)}: expected ('exp' | 'sigmoid', vmin, vmax), vmin < vmax")
            if kind == "sigmoid" and math.isinf(vmax):
                raise ValueError(f"{what} {(kind, vmin, vmax)}: 'sigmoid' needs a finite vmax")

    @staticmethod
    def mode_from_json(value, field: str) -> tuple:
        """A confidence mode as `to_dict` writes it ({kind, vmin, vmax}, null = unbounded) or as
        a list/tuple (kind, vmin, vmax) -> (kind, vmin, vmax) with math.inf for an open side."""
        if isinstance(value, dict):
            if set(value) != {"kind", "vmin", "vmax"}:
                raise ValueError(f"{field} {value!r}: expected the keys kind, vmin, vmax")
            kind, vmin, vmax = value["kind"], value["vmin"], value["vmax"]
        elif isinstance(value, (list, tuple)) and len(value) == 3:
            kind, vmin, vmax = value
        else:
            raise ValueError(f"{field} {value!r}: expected {{kind, vmin, vmax}} or [kind, vmin, vmax]")
        if not isinstance(kind, str) or not isinstance(vmin, (int, float)) or isinstance(vmin, bool):
            raise ValueError(f"{field} {value!r}: kind must be a string and vmin a number")
        if vmax is not None and (not isinstance(vmax, (int, float)) or isinstance(vmax, bool)):
            raise ValueError(f"{field} {value!r}: vmax must be a number or null")
        return (kind, float(vmin), INF if vmax is None else float(vmax))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["dpt_layer_dims"] = list(self.dpt_layer_dims)
        d["hooks"] = self.hooks
        d["output_mode"] = self.output_mode
        for k in ("conf_mode", "desc_conf_mode"):
            kind, vmin, vmax = d[k]
            # JSON has no infinity: an unbounded side is null
            d[k] = {"kind": kind, "vmin": vmin, "vmax": None if math.isinf(vmax) else vmax}
        return d

    def postprocess_text(self) -> dict:
        """What the exported graphs apply to the raw head outputs (model.json "postprocess")."""

        def conf(mode):
            kind, vmin, vmax = mode
            if kind == "sigmoid":
                return f"{vmin:g} + {vmax - vmin:g} * sigmoid(x) (applied)"
            e = "exp(x)" if math.isinf(vmax) else f"min(exp(x), {vmax - vmin:g})"
            return (f"{vmin:g}+{e}" if vmin else e) + " (applied)"

        depth = {"exp": "xyz/|xyz|*(exp(|xyz|)-1)", "square": "xyz*|xyz|", "linear": "xyz"}[self.depth_mode]
        return {
            "desc": "unit L2 (already applied)", "desc_conf": conf(self.desc_conf_mode), "conf": conf(self.conf_mode),
            "pts3d": f"{depth} (applied); pts3d2 is in view 1's camera frame",
            "vis": "raw logits: sigmoid(vis1) > 0.5 = query pixel visible in the target view",
        }


FULL = NetConfig(name="full", width=512, height=384)

# CPU model: 256x192 input (16x12 = 192 tokens), narrow encoder/decoder, slim heads.
SMALL = NetConfig(
    name="small",
    width=256,
    height=192,
    patch=16,
    enc_dim=256,
    enc_depth=6,
    enc_heads=4,
    dec_dim=128,
    dec_depth=4,
    dec_heads=2,
    local_hidden_factor=0.75,
    dpt_layer_dims=(32, 64, 128, 256),
    dpt_feature_dim=64,
    dpt_last_dim=32,
)

# Test-only model for golden files (committed, so it must stay a few MB): 64x48 input.
TINY = NetConfig(
    name="tiny",
    width=64,
    height=48,
    patch=16,
    enc_dim=64,
    enc_depth=2,
    enc_heads=1,
    dec_dim=32,
    dec_depth=4,
    dec_heads=1,
    local_hidden_factor=1.0 / 3.0,
    dpt_layer_dims=(8, 16, 32, 64),
    dpt_feature_dim=16,
    dpt_last_dim=8,
)

CONFIGS = {"full": FULL, "small": SMALL, "tiny": TINY}


def get_config(name: str, **overrides) -> NetConfig:
    if name not in CONFIGS:
        raise ValueError(f"unknown config {name!r}; choose one of {sorted(CONFIGS)}")
    cfg = CONFIGS[name]
    if overrides:
        cfg = replace(cfg, **overrides)
    cfg.validate()
    return cfg


def parse_output_mode(mode: str) -> dict:
    """Parse 'pts3d+desc24' / 'pts3d+desc24+vis' (naver's int(output_mode[10:]) fails on '+vis')."""
    parts = mode.split("+")
    if not parts or parts[0] != "pts3d":
        raise ValueError(f"unsupported output_mode {mode!r}: must start with 'pts3d'")
    desc = [p for p in parts if p.startswith("desc")]
    if len(desc) != 1 or not desc[0][4:].isdigit():
        raise ValueError(f"unsupported output_mode {mode!r}: needs exactly one 'descN'")
    unknown = [p for p in parts[1:] if not (p.startswith("desc") or p in ("vis", "mask"))]
    if unknown:
        raise ValueError(f"unsupported output_mode {mode!r}: unknown parts {unknown}")
    return {"desc_dim": int(desc[0][4:]), "vis": "vis" in parts, "mask": "mask" in parts}
