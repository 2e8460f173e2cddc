import math

import pytest
import torch
import torch.nn.functional as F

from pointst3r_net.config import get_config, parse_output_mode
from pointst3r_net.flops import count_flops, param_counts
from pointst3r_net.model import build_model, pixel_shuffle, rope_tables, apply_rope, count_params


def test_full_param_counts_match_fact_sheet():
    p_novis = param_counts(get_config("full", has_vis=False))
    p_vis = param_counts(get_config("full"))
    assert abs(p_novis["total"] / 1e6 - 688.6) < 0.1
    assert abs(p_vis["total"] / 1e6 - 718.0) < 0.5
    assert round(p_novis["encoder"] / 1e6) == 303
    assert round(p_novis["decoders"] / 1e6) == 228
    assert round(p_novis["dpt_head_per_view"] / 1e6) == 20
    assert round(p_novis["desc_head_per_view"] / 1e6) == 59


def test_full_flops_match_fact_sheet():
    f = count_flops(get_config("full", has_vis=False))
    assert abs(f["encoder_per_image"] / 1e9 - 523) < 3
    assert abs(f["decoder_both_views"] / 1e9 - 437) < 3
    assert abs(f["dpt_head_per_view"] / 1e9 - 187) < 2
    assert abs(f["desc_head_per_view"] / 1e9 - 90) < 1


def test_official_key_names():
    keys = set(build_model(get_config("full"), device="meta").state_dict())
    for k in [
        "patch_embed.proj.weight", "enc_blocks.23.attn.qkv.weight", "enc_blocks.0.mlp.fc2.bias", "enc_norm.weight",
        "decoder_embed.weight", "dec_blocks.11.cross_attn.projq.weight", "dec_blocks2.0.cross_attn.projv.bias",
        "dec_blocks2.11.norm_y.weight", "dec_blocks.0.norm3.bias", "dec_norm.weight",
        "downstream_head1.dpt.act_postprocess.0.1.weight", "downstream_head2.dpt.act_postprocess.3.1.bias",
        "downstream_head1.dpt.scratch.layer4_rn.weight", "downstream_head1.dpt.scratch.refinenet4.resConfUnit1.conv1.weight",
        "downstream_head1.dpt.scratch.refinenet1.out_conv.bias", "downstream_head2.dpt.head.4.weight",
        "downstream_head1.head_local_features.fc1.weight", "downstream_head2.head_local_features.fc2.bias",
        "downstream_head1.head_vis.fc1.weight", "downstream_head2.head_vis.fc2.weight",
    ]:
        assert k in keys, k
    sd = build_model(get_config("full"), device="meta").state_dict()
    assert tuple(sd["downstream_head1.head_local_features.fc2.weight"].shape) == (6400, 7168)
    assert tuple(sd["downstream_head1.head_vis.fc2.weight"].shape) == (256, 7168)
    assert not any("rope" in k for k in keys)


def test_rope_matches_reference_formula():
    # independent per-token formula: first half of the head rotates with y, second with x
    gh, gw, D = 3, 4, 16
    cos, sin = rope_tables(gh, gw, D, 100.0)
    x = torch.randn(1, 2, gh * gw, D)
    got = apply_rope(x, cos, sin)
    dh = D // 2
    inv = 1.0 / (100.0 ** (torch.arange(0, dh, 2).float() / dh))
    for n in range(gh * gw):
        y, xx = n // gw, n % gw
        for half, pos in ((0, y), (1, xx)):
            t = x[..., n, half * dh:(half + 1) * dh]
            f = torch.cat([pos * inv, pos * inv])
            t1, t2 = t[..., : dh // 2], t[..., dh // 2:]
            rot = torch.cat([-t2, t1], -1)
            ref = t * f.cos() + rot * f.sin()
            assert torch.allclose(got[..., n, half * dh:(half + 1) * dh], ref, atol=1e-6)


def test_pixel_shuffle_matches_torch():
    B, gh, gw, r, c = 2, 3, 5, 4, 3
    x = torch.randn(B, gh * gw, c * r * r)
    ref = F.pixel_shuffle(x.transpose(-1, -2).reshape(B, c * r * r, gh, gw), r)
    assert torch.equal(pixel_shuffle(x, r, gh, gw), ref)


def test_small_forward_shapes_and_postprocess():
    cfg = get_config("small")
    torch.manual_seed(0)
    net = build_model(cfg).eval()
    img = torch.rand(1, 3, cfg.height, cfg.width) * 2 - 1
    with torch.no_grad():
        out = net(img, img.flip(-1))
    H, W = cfg.height, cfg.width
    assert out["desc1"].shape == (1, H, W, 24)
    assert out["pts3d2"].shape == (1, H, W, 3)
    assert out["vis1"].shape == (1, H, W)
    assert torch.allclose(out["desc1"].norm(dim=-1), torch.ones(1, H, W), atol=1e-5)
    assert (out["conf1"] > 1).all() and (out["desc_conf2"] > 0).all()
    # decoder symmetry: view 2 through dec_blocks2 differs from view 1 through dec_blocks
    assert not torch.allclose(out["desc1"], out["desc2"])


def test_small_budget():
    cfg = get_config("small")
    f = count_flops(cfg)
    assert f["per_target_frame_decoder_heads_2d"] < 4e9
    assert count_params(build_model(cfg, device="meta")) < 20e6


def test_output_mode_parse():
    assert parse_output_mode("pts3d+desc24") == {"desc_dim": 24, "vis": False, "mask": False}
    assert parse_output_mode("pts3d+desc24+vis") == {"desc_dim": 24, "vis": True, "mask": False}
    with pytest.raises(ValueError):
        parse_output_mode("pts3d+vis")
