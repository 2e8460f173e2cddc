"""PointSt3R / MASt3R network, written from the architecture fact sheet.

Module and parameter names equal the official checkpoint key names (``enc_blocks.0.attn.qkv``,
``dec_blocks2.3.cross_attn.projq``, ``downstream_head1.dpt.scratch.refinenet1.out_conv``,
``downstream_head1.head_local_features.fc1``, ``downstream_head1.head_vis.fc2`` ...).

Everything is ONNX friendly: RoPE2D uses cos/sin tables precomputed for the fixed token grid,
attention is explicit matmul + softmax, pixel shuffle is reshape + transpose.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import NetConfig


# ----------------------------------------------------------------------------- RoPE2D
def rope_tables(grid_h: int, grid_w: int, head_dim: int, freq: float = 100.0):
    """cos/sin tables [N, head_dim] for a row-major (y, x) integer grid.

    The first half of a head rotates with y, the second half with x. Inside a half of size
    Dh: inv_freq = 1 / freq^(arange(0, Dh, 2) / Dh), duplicated (cat(f, f)).
    """
    dh = head_dim // 2
    inv_freq = 1.0 / (freq ** (torch.arange(0, dh, 2, dtype=torch.float32, device="cpu") / dh))
    ys = torch.arange(grid_h, dtype=torch.float32, device="cpu").repeat_interleave(grid_w)  # row-major
    xs = torch.arange(grid_w, dtype=torch.float32, device="cpu").repeat(grid_h)
    fy = torch.einsum("i,j->ij", ys, inv_freq)
    fx = torch.einsum("i,j->ij", xs, inv_freq)
    fy = torch.cat((fy, fy), dim=-1)
    fx = torch.cat((fx, fx), dim=-1)
    cos = torch.cat((fy.cos(), fx.cos()), dim=-1)
    sin = torch.cat((fy.sin(), fx.sin()), dim=-1)
    return cos, sin


def rotate_half_2d(x: torch.Tensor) -> torch.Tensor:
    """rotate_half applied separately to the y half and the x half of the last dim."""
    d = x.shape[-1]
    q = d // 4
    a1, a2, b1, b2 = x[..., :q], x[..., q : 2 * q], x[..., 2 * q : 3 * q], x[..., 3 * q :]
    return torch.cat((-a2, a1, -b2, b1), dim=-1)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    # x: [B, heads, N, D]; cos/sin: [N, D]
    return x * cos + rotate_half_2d(x) * sin


# ----------------------------------------------------------------------------- blocks
class Mlp(nn.Module):
    def __init__(self, in_features: int, hidden_features: int, out_features: int | None = None):
        super().__init__()
        out_features = out_features or in_features
        self.fc1 = nn.Linear(in_features, hidden_features)
        self.act = nn.GELU()  # exact (erf)
        self.fc2 = nn.Linear(hidden_features, out_features)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


def _attend(q, k, v, scale):
    attn = torch.matmul(q, k.transpose(-2, -1)) * scale
    attn = attn.softmax(dim=-1)
    return torch.matmul(attn, v)


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim ** -0.5
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, cos, sin):
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        q = apply_rope(q, cos, sin)
        k = apply_rope(k, cos, sin)
        out = _attend(q, k, v, self.scale).transpose(1, 2).reshape(B, N, C)
        return self.proj(out)


class CrossAttention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.scale = self.head_dim ** -0.5
        self.projq = nn.Linear(dim, dim)
        self.projk = nn.Linear(dim, dim)
        self.projv = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def _heads(self, t):
        B, N, C = t.shape
        return t.reshape(B, N, self.num_heads, self.head_dim).transpose(1, 2)

    def forward(self, query, key, value, cos_q, sin_q, cos_k, sin_k):
        B, Nq, C = query.shape
        q = apply_rope(self._heads(self.projq(query)), cos_q, sin_q)
        k = apply_rope(self._heads(self.projk(key)), cos_k, sin_k)
        v = self._heads(self.projv(value))
        out = _attend(q, k, v, self.scale).transpose(1, 2).reshape(B, Nq, C)
        return self.proj(out)


class Block(nn.Module):
    """Pre-norm ViT encoder block."""

    def __init__(self, dim, num_heads, mlp_ratio, eps):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x, cos, sin):
        x = x + self.attn(self.norm1(x), cos, sin)
        x = x + self.mlp(self.norm2(x))
        return x


class DecoderBlock(nn.Module):
    def __init__(self, dim, num_heads, mlp_ratio, eps):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.attn = Attention(dim, num_heads)
        self.cross_attn = CrossAttention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        self.norm3 = nn.LayerNorm(dim, eps=eps)
        self.norm_y = nn.LayerNorm(dim, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x, y, cos, sin):
        x = x + self.attn(self.norm1(x), cos, sin)
        y_ = self.norm_y(y)
        x = x + self.cross_attn(self.norm2(x), y_, y_, cos, sin, cos, sin)
        x = x + self.mlp(self.norm3(x))
        return x


class PatchEmbed(nn.Module):
    def __init__(self, patch, dim):
        super().__init__()
        self.patch_size = patch
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, img):
        x = self.proj(img)  # B, D, h, w
        return x.flatten(2).transpose(1, 2)  # B, N, D (row-major)


# ----------------------------------------------------------------------------- DPT
def upsample2(x):
    if torch.onnx.is_in_onnx_export():
        return _upsample2_export(x)
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


def _upsample2_matrix(n: int) -> torch.Tensor:
    """[2n, n]: row i holds the two weights `upsample2` gives output i along an axis of size n
    (bilinear, align_corners), computed in float32 as PyTorch's CPU kernel computes them."""
    m = 2 * n
    scale = np.float32(n - 1) / np.float32(m - 1)
    a = np.zeros((m, n), np.float32)
    for i in range(m):
        src = scale * np.float32(i)
        i0 = min(int(src), n - 1)
        lam = np.float32(min(max(src - np.float32(i0), np.float32(0)), np.float32(1)))
        a[i, i0] += np.float32(1) - lam
        a[i, i0 + (1 if i0 < n - 1 else 0)] += lam
    return torch.from_numpy(a)


def _upsample2_export(x):
    """`upsample2` for the exported graphs, separably: rows by a Resize of the height alone,
    then columns by a product with the constant [W, 2W] interpolation matrix. Bilinear
    interpolation is separable, so this is the same interpolation (to float rounding). tract
    resamples the innermost axis of a Resize element by element, about 4x slower than this
    (22 ms against 4.8 ms for the DPT head's 96x128 -> 192x256, 32 channels)."""
    w = x.shape[-1]
    y = F.interpolate(x, scale_factor=(2.0, 1.0), mode="bilinear", align_corners=True)
    with warnings.catch_warnings():  # the width is fixed for the graph: a constant is right
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        awt = _upsample2_matrix(int(w)).t().contiguous().to(x.dtype)
    return torch.matmul(y, awt)


class Interpolate2(nn.Module):
    def forward(self, x):
        return upsample2(x)


class ResidualConvUnit(nn.Module):
    def __init__(self, features):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, 1, 1, bias=True)
        self.conv2 = nn.Conv2d(features, features, 3, 1, 1, bias=True)

    def forward(self, x):
        out = self.conv1(F.relu(x))
        out = self.conv2(F.relu(out))
        return out + x


class FeatureFusionBlock(nn.Module):
    def __init__(self, features):
        super().__init__()
        self.resConfUnit1 = ResidualConvUnit(features)  # unused in refinenet4 (kept for key names)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1, 1, 0, bias=True)

    def forward(self, x0, x1=None):
        out = x0
        if x1 is not None:
            out = out + self.resConfUnit1(x1)
        out = self.resConfUnit2(out)
        out = upsample2(out)
        return self.out_conv(out)


class Scratch(nn.Module):
    def __init__(self, layer_dims, feature_dim):
        super().__init__()
        for i, d in enumerate(layer_dims):
            setattr(self, f"layer{i + 1}_rn", nn.Conv2d(d, feature_dim, 3, 1, 1, bias=False))
        for i in range(4):
            setattr(self, f"refinenet{i + 1}", FeatureFusionBlock(feature_dim))


class DPTAdapter(nn.Module):
    def __init__(self, dim_tokens, layer_dims, feature_dim, last_dim, num_channels):
        super().__init__()
        ld = layer_dims
        self.act_postprocess = nn.ModuleList(
            [
                nn.Sequential(nn.Conv2d(dim_tokens[0], ld[0], 1), nn.ConvTranspose2d(ld[0], ld[0], 4, stride=4)),
                nn.Sequential(nn.Conv2d(dim_tokens[1], ld[1], 1), nn.ConvTranspose2d(ld[1], ld[1], 2, stride=2)),
                nn.Sequential(nn.Conv2d(dim_tokens[2], ld[2], 1)),
                nn.Sequential(nn.Conv2d(dim_tokens[3], ld[3], 1), nn.Conv2d(ld[3], ld[3], 3, stride=2, padding=1)),
            ]
        )
        self.scratch = Scratch(layer_dims, feature_dim)
        self.head = nn.Sequential(
            nn.Conv2d(feature_dim, feature_dim // 2, 3, 1, 1),
            Interpolate2(),
            nn.Conv2d(feature_dim // 2, last_dim, 3, 1, 1),
            nn.ReLU(),
            nn.Conv2d(last_dim, num_channels, 1, 1, 0),
        )

    def forward(self, hooks, grid_h, grid_w):
        """hooks: 4 token maps [B, N, C_i] -> [B, num_channels, H, W]."""
        layers = []
        for i, t in enumerate(hooks):
            B, N, C = t.shape
            x = t.transpose(1, 2).reshape(B, C, grid_h, grid_w)
            layers.append(self.act_postprocess[i](x))
        s = self.scratch
        l1, l2, l3, l4 = s.layer1_rn(layers[0]), s.layer2_rn(layers[1]), s.layer3_rn(layers[2]), s.layer4_rn(layers[3])
        p4 = s.refinenet4(l4)[:, :, : l3.shape[2], : l3.shape[3]]
        p3 = s.refinenet3(p4, l3)
        p2 = s.refinenet2(p3, l2)
        p1 = s.refinenet1(p2, l1)
        return self.head(p1)


def reg_conf(x: torch.Tensor, mode: tuple) -> torch.Tensor:
    """A confidence map from its raw channel, as the official ``reg_dense_conf`` (mode =
    (kind, vmin, vmax)): 'exp' -> vmin + exp(x) clipped at vmax - vmin, 'sigmoid' ->
    vmin + (vmax - vmin) * sigmoid(x). A zero vmin and an infinite vmax add no node."""
    kind, vmin, vmax = mode
    if kind == "sigmoid":
        return (vmax - vmin) * torch.sigmoid(x) + vmin
    y = torch.exp(x)
    if not math.isinf(vmax):
        y = y.clamp(max=vmax - vmin)
    return vmin + y if vmin else y


def pixel_shuffle(x: torch.Tensor, r: int, grid_h: int, grid_w: int) -> torch.Tensor:
    """[B, N, C*r*r] tokens (row-major grid) -> [B, C, grid_h*r, grid_w*r].

    Same as transpose(-1,-2).view(B, C*r*r, h, w) followed by F.pixel_shuffle(r): the channel
    index of output channel c, sub-pixel (i, j) is c*r*r + i*r + j.
    """
    B, N, K = x.shape
    c = K // (r * r)
    x = x.reshape(B, grid_h, grid_w, c, r, r)
    x = x.permute(0, 3, 1, 4, 2, 5)  # B, c, h, i, w, j
    return x.reshape(B, c, grid_h * r, grid_w * r)


class Head(nn.Module):
    """downstream_head{1,2}: DPT (pts3d+conf) + local-feature MLP + optional visibility MLP."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.cfg = cfg
        idim = cfg.enc_dim + cfg.dec_dim
        self.dpt = DPTAdapter(
            [cfg.enc_dim, cfg.dec_dim, cfg.dec_dim, cfg.dec_dim],
            list(cfg.dpt_layer_dims),
            cfg.dpt_feature_dim,
            cfg.dpt_last_dim,
            num_channels=4,
        )
        p2 = cfg.patch * cfg.patch
        self.head_local_features = Mlp(idim, cfg.local_hidden, (cfg.local_feat_dim + 1) * p2)
        if cfg.has_vis:
            self.head_vis = Mlp(idim, cfg.local_hidden, p2)

    def local(self, enc, dec_last, grid=None):
        """-> desc [B,H,W,24] (unit), desc_conf [B,H,W], vis logits [B,H,W] or None.
        grid: token grid (rows, cols) when it is not the configured one (training crops)."""
        cfg = self.cfg
        gh, gw = grid or cfg.grid
        cat = torch.cat([enc, dec_last], dim=-1)
        lf = pixel_shuffle(self.head_local_features(cat), cfg.patch, gh, gw)  # B, 25, H, W
        lf = lf.permute(0, 2, 3, 1)
        d = lf[..., : cfg.local_feat_dim]
        desc = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
        desc_conf = reg_conf(lf[..., cfg.local_feat_dim], cfg.desc_conf_mode)
        vis = None
        if cfg.has_vis:
            vis = pixel_shuffle(self.head_vis(cat), cfg.patch, gh, gw)[:, 0]
        return desc, desc_conf, vis

    def local_export(self, enc, dec_last):
        """`local` as the exported decoder graph computes it: the same values, fewer passes
        over the 192x256x25 head output (measured under tract, see examples/profile_graph.rs).

        `local` runs fc2 to [B, N, 25*r*r] (row c*r*r + i*r + j), pixel-shuffles all 25
        channels, moves them last, slices the 24 descriptor channels and normalises them: five
        passes over ~5 MB per view. Here fc2 is split by rows, each output element keeping its
        dot product: the r*r confidence rows are one product; the descriptor rows are r
        products, one per sub-pixel row i with its rows ordered (j, c), so that concatenating
        the r results along a new axis after the token row is the pixel shuffle and leaves the
        24 channels of a pixel contiguous, where they are normalised in one fused pass. The
        weight slicing and reordering act on parameters only: the ONNX exporter folds them
        into initializers.

        -> desc [B,H,W,24] (unit), desc_conf [B,H,W], vis [B,H,W] or None.
        """
        cfg = self.cfg
        gh, gw = cfg.grid
        r, dd = cfg.patch, cfg.local_feat_dim
        r2 = r * r
        cat = torch.cat([enc, dec_last], dim=-1)
        mlp = self.head_local_features
        hid = mlp.act(mlp.fc1(cat))
        B = hid.shape[0]
        w, b = mlp.fc2.weight, mlp.fc2.bias
        wd = w[: dd * r2].reshape(dd, r, r, -1).permute(1, 2, 0, 3).reshape(r, r * dd, -1)  # i, (j, c), k
        bd = b[: dd * r2].reshape(dd, r, r).permute(1, 2, 0).reshape(r, r * dd)
        rows = [F.linear(hid, wd[i], bd[i]).reshape(B, gh, 1, gw * r, dd) for i in range(r)]
        d = torch.cat(rows, dim=2)  # B, token row, i, (token column, j), c
        # d / |d| in the form tract fuses into one pass (its RMS norm): d / sqrt(mean(d^2) + tiny)
        # / sqrt(24). `tiny` (the smallest normal float) is only there for tract's pattern, which
        # wants an epsilon; any mean(d^2) above 1e-31 absorbs it exactly, so only an all-zero
        # descriptor differs (0 here, NaN in `local`).
        tiny = torch.finfo(torch.float32).tiny
        d = d / torch.sqrt((d * d).mean(dim=-1, keepdim=True) + tiny) * (1.0 / math.sqrt(dd))
        desc = d.reshape(B, gh * r, gw * r, dd)
        conf = F.linear(hid, w[dd * r2 :], b[dd * r2 :]).reshape(B, gh, gw, r, r)
        desc_conf = reg_conf(conf.transpose(2, 3).reshape(B, gh * r, gw * r), cfg.desc_conf_mode)
        vis = None
        if cfg.has_vis:
            vis = pixel_shuffle(self.head_vis(cat), cfg.patch, gh, gw)[:, 0]
        return desc, desc_conf, vis

    def pointmap(self, hooks, onnx_friendly: bool = False, grid=None):
        """hooks: 4 token maps -> pts3d [B,H,W,3], conf [B,H,W]."""
        gh, gw = grid or self.cfg.grid
        out = self.dpt(hooks, gh, gw).permute(0, 2, 3, 1)
        xyz = out[..., 0:3]
        d = torch.linalg.vector_norm(xyz, dim=-1, keepdim=True)
        mode = self.cfg.depth_mode
        if mode == "linear":
            pts3d = xyz
        else:
            if mode == "square":
                e = d * d
            else:
                e = (torch.exp(d) - 1.0) if onnx_friendly else torch.expm1(d)
            pts3d = xyz / d.clamp(min=1e-8) * e
        conf = reg_conf(out[..., 3], self.cfg.conf_mode)
        return pts3d, conf


# ----------------------------------------------------------------------------- network
class PointSt3RNet(nn.Module):
    def __init__(self, cfg: NetConfig, init: str = "train"):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        eps = cfg.ln_eps
        self.patch_embed = PatchEmbed(cfg.patch, cfg.enc_dim)
        self.enc_blocks = nn.ModuleList(
            [Block(cfg.enc_dim, cfg.enc_heads, cfg.mlp_ratio, eps) for _ in range(cfg.enc_depth)]
        )
        self.enc_norm = nn.LayerNorm(cfg.enc_dim, eps=eps)
        self.decoder_embed = nn.Linear(cfg.enc_dim, cfg.dec_dim)
        self.dec_blocks = nn.ModuleList(
            [DecoderBlock(cfg.dec_dim, cfg.dec_heads, cfg.mlp_ratio, eps) for _ in range(cfg.dec_depth)]
        )
        self.dec_blocks2 = nn.ModuleList(
            [DecoderBlock(cfg.dec_dim, cfg.dec_heads, cfg.mlp_ratio, eps) for _ in range(cfg.dec_depth)]
        )
        self.dec_norm = nn.LayerNorm(cfg.dec_dim, eps=eps)
        self.downstream_head1 = Head(cfg)
        self.downstream_head2 = Head(cfg)
        self.reset_rope()
        if not any(p.is_meta for p in self.parameters()):
            self.apply(_init_weights)
            self._scale_output_convs()
            if init == "train":
                self._symmetric_init()
            elif init != "random":
                raise ValueError(f"init must be 'train' or 'random', got {init!r}")

    # RoPE tables are non-persistent buffers (not in the state dict), recomputed for the grid.
    def reset_rope(self, device=None):
        gh, gw = self.cfg.grid
        if device is None:
            device = self.patch_embed.proj.weight.device
            if device.type == "meta":  # meta-constructed model: tables on CPU until weights arrive
                device = "cpu"
        dev = device
        ce, se = rope_tables(gh, gw, self.cfg.enc_dim // self.cfg.enc_heads, self.cfg.rope_freq)
        cd, sd = rope_tables(gh, gw, self.cfg.dec_dim // self.cfg.dec_heads, self.cfg.rope_freq)
        for name, t in (("rope_cos_enc", ce), ("rope_sin_enc", se), ("rope_cos_dec", cd), ("rope_sin_dec", sd)):
            self.register_buffer(name, t.to(dev), persistent=False)

    def _symmetric_init(self):
        """Initialisation for training from scratch (weights from a checkpoint replace it).

        * Sub-pixel-tied heads: the local-feature and visibility MLPs emit a value per channel
          and sub-pixel (pixel shuffle); we start every sub-pixel of a channel from the same
          fc2 row, so a token's 16x16 descriptors start equal and a point that moves a pixel or
          two keeps its descriptor. With independent rows a 2-pixel shift gave unrelated
          descriptors (cosine 0.03 between corresponding pixels of frames 2 apart) and InfoNCE
          sat at its give-up value for 500+ steps; tied, it fell below it within 50.
        * Symmetric views: DUSt3R builds `dec_blocks2` as a deepcopy of `dec_blocks`; we also
          start `downstream_head2` as a copy of `downstream_head1`, so both views' descriptors
          start in the same space.
        """
        r2 = self.cfg.patch * self.cfg.patch
        with torch.no_grad():
            for mlp in (self.downstream_head1.head_local_features, getattr(self.downstream_head1, "head_vis", None)):
                if mlp is None:
                    continue
                w, b = mlp.fc2.weight, mlp.fc2.bias
                c = w.shape[0] // r2
                w.copy_(w.reshape(c, r2, -1)[:, :1].expand(c, r2, w.shape[1]).reshape(w.shape))
                b.copy_(b.reshape(c, r2)[:, :1].expand(c, r2).reshape(-1))
            self.dec_blocks2.load_state_dict(self.dec_blocks.state_dict())
            self.downstream_head2.load_state_dict(self.downstream_head1.state_dict())

    def _scale_output_convs(self):
        # keep random-init outputs in a sane range (pts3d = expm1(|x|) explodes otherwise)
        with torch.no_grad():
            for h in (self.downstream_head1, self.downstream_head2):
                h.dpt.head[4].weight.mul_(0.1)
                h.dpt.head[4].bias.zero_()

    def rope(self, part: str, grid=None):
        """RoPE (cos, sin) of the encoder ('enc') or decoder ('dec') for a token grid.

        The configured grid uses the precomputed buffers (what the exported graphs hold as
        constants); any other grid (training on crops: RoPE only sees relative positions, so
        the grid size is free) gets tables computed once and cached."""
        if grid is None or tuple(grid) == tuple(self.cfg.grid):
            return getattr(self, f"rope_cos_{part}"), getattr(self, f"rope_sin_{part}")
        cache = self.__dict__.setdefault("_rope_cache", {})
        dev = self.rope_cos_enc.device
        key = (part, int(grid[0]), int(grid[1]), str(dev))
        if key not in cache:
            dim, heads = (self.cfg.enc_dim, self.cfg.enc_heads) if part == "enc" else (self.cfg.dec_dim, self.cfg.dec_heads)
            c, s = rope_tables(int(grid[0]), int(grid[1]), dim // heads, self.cfg.rope_freq)
            cache[key] = (c.to(dev), s.to(dev))
        return cache[key]

    def grid_of(self, img: torch.Tensor):
        """Token grid of a [B,3,H,W] image (H, W multiples of the patch)."""
        p = self.cfg.patch
        H, W = int(img.shape[-2]), int(img.shape[-1])
        if H % p or W % p:
            raise ValueError(f"image {W}x{H} is not a multiple of the patch {p}")
        return H // p, W // p

    # --- encoder
    def encode(self, img: torch.Tensor) -> torch.Tensor:
        """normalised image [B,3,H,W] -> tokens after enc_norm [B,N,enc_dim]."""
        x = self.patch_embed(img)
        # exported graphs have the configured size: no shape arithmetic in the trace
        grid = None if torch.jit.is_tracing() else self.grid_of(img)
        c, s = self.rope("enc", grid)
        for blk in self.enc_blocks:
            x = blk(x, c, s)
        return self.enc_norm(x)

    # --- decoder
    def decode(self, f1: torch.Tensor, f2: torch.Tensor, grid=None):
        """-> two lists of dec_depth+1 token maps [enc_out, dec_1, ..., dec_L (dec_norm'd)]."""
        out1, out2 = [f1], [f2]
        x1, x2 = self.decoder_embed(f1), self.decoder_embed(f2)
        c, s = self.rope("dec", grid)
        for blk1, blk2 in zip(self.dec_blocks, self.dec_blocks2):
            n1 = blk1(x1, x2, c, s)
            n2 = blk2(x2, x1, c, s)
            x1, x2 = n1, n2
            out1.append(x1)
            out2.append(x2)
        out1[-1] = self.dec_norm(out1[-1])
        out2[-1] = self.dec_norm(out2[-1])
        return out1, out2

    def hooks(self, dec_list):
        return [dec_list[i] for i in self.cfg.hooks]

    def forward(self, img1: torch.Tensor, img2: torch.Tensor, pointmap: bool = True):
        """Both views must have the same size; any multiple of the patch (training crops) works."""
        if img1.shape != img2.shape:
            raise ValueError(f"views differ in shape: {tuple(img1.shape)} vs {tuple(img2.shape)}")
        grid = self.grid_of(img1)
        grid = None if grid == tuple(self.cfg.grid) else grid
        if self.training and img1.shape[0] == img2.shape[0]:
            # siamese encoder: one batched pass over both views (same weights, same result)
            f = self.encode(torch.cat([img1, img2], 0))
            f1, f2 = f[: img1.shape[0]], f[img1.shape[0]:]
        else:
            f1, f2 = self.encode(img1), self.encode(img2)
        return self.forward_tokens(f1, f2, pointmap=pointmap, grid=grid)

    def forward_tokens(self, f1, f2, pointmap: bool = True, onnx_friendly: bool = False, grid=None):
        d1, d2 = self.decode(f1, f2, grid=grid)
        res = {}
        for v, (head, dl) in enumerate(((self.downstream_head1, d1), (self.downstream_head2, d2)), start=1):
            desc, desc_conf, vis = head.local(dl[0], dl[-1], grid=grid)
            res[f"desc{v}"] = desc
            res[f"desc_conf{v}"] = desc_conf
            if vis is not None:
                res[f"vis{v}"] = vis
            if pointmap:
                pts, conf = head.pointmap(self.hooks(dl), onnx_friendly=onnx_friendly, grid=grid)
                res[f"pts3d{v}"] = pts  # view 2: pts3d_in_other_view (view 1's camera frame)
                res[f"conf{v}"] = conf
        return res


def _init_weights(m):
    if isinstance(m, nn.Linear):
        nn.init.xavier_uniform_(m.weight)
        if m.bias is not None:
            nn.init.zeros_(m.bias)
    elif isinstance(m, nn.LayerNorm):
        nn.init.ones_(m.weight)
        nn.init.zeros_(m.bias)


def normalise_image(rgb_uint8: torch.Tensor) -> torch.Tensor:
    """uint8/float RGB [B,3,H,W] in 0..255 -> (rgb/255 - 0.5)/0.5."""
    return (rgb_uint8.float() / 255.0 - 0.5) / 0.5


def count_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def build_model(cfg: NetConfig, device=None, init: str = "train") -> PointSt3RNet:
    """init: 'train' (sub-pixel-tied, symmetric views: see PointSt3RNet._symmetric_init) or
    'random' (every weight drawn independently: the golden files' test models)."""
    if device is not None and torch.device(device).type == "meta":
        with torch.device("meta"):
            m = PointSt3RNet(cfg, init=init)
        return m
    return PointSt3RNet(cfg, init=init)
