import argparse
import re
import time

import pytest
import torch

from pointst3r_net.checkpoint import (CheckpointError, load_checkpoint, load_state_dict_into, model_args_string,
                                      official_state_dict, parse_model_args, read_checkpoint)
from pointst3r_net.config import get_config
from pointst3r_net.model import build_model


def _save_official(net, path, layer_rn_alias=True, drop_canonical=False):
    sd = official_state_dict(net, layer_rn_alias=layer_rn_alias)
    if drop_canonical:
        sd = {k: v for k, v in sd.items() if "_rn." not in k or "layer_rn." in k}
    args = argparse.Namespace(model=model_args_string(net.cfg))
    torch.save({"model": sd, "args": args, "epoch": 1}, path)


def test_full_size_round_trip(tmp_path):
    """A random full-size PointSt3R-vis model saved under the official key names loads back exactly."""
    t0 = time.time()
    cfg = get_config("full")
    torch.manual_seed(0)
    src = build_model(cfg, device="meta")
    src.to_empty(device="cpu")
    with torch.no_grad():
        for p in src.parameters():
            p.normal_(0, 0.02)
    src.reset_rope()
    path = tmp_path / "PointSt3R_random.pth"
    _save_official(src, path)
    sd, args = read_checkpoint(path)
    assert args["output_mode"] == "pts3d+desc24+vis" and args["output"]["vis"]
    assert "mask_token" in sd and "downstream_head1.dpt.scratch.layer_rn.0.weight" in sd
    dst = build_model(cfg, device="meta")
    rep = load_state_dict_into(dst, sd, args=args)
    assert rep.missing == [] and rep.unexpected == []
    assert rep.ignored == ["mask_token"] and rep.vis_loaded
    src_sd = src.state_dict()
    for k, v in dst.state_dict().items():
        assert torch.equal(v, src_sd[k]), k
    assert dst.rope_cos_enc.device.type == "cpu"
    assert torch.equal(dst.rope_cos_enc, src.rope_cos_enc)
    print(f"full round trip {time.time() - t0:.1f}s")


def test_layer_rn_alias_only_and_mast3r_without_vis(tmp_path):
    cfg = get_config("small", has_vis=False)
    net = build_model(cfg)
    path = tmp_path / "mast3r_like.pth"
    _save_official(net, path, drop_canonical=True)
    sd, _ = read_checkpoint(path)
    assert not any(".layer1_rn." in k for k in sd)
    # a vis model loads a checkpoint without vis heads: heads stay initialised, report says so
    dst = build_model(get_config("small"))
    rep = load_checkpoint(dst, path)
    assert not rep.vis_loaded and all(".head_vis." in k for k in rep.missing)
    assert len(rep.aliased) == 8
    assert torch.equal(dst.downstream_head2.dpt.scratch.layer3_rn.weight, net.downstream_head2.dpt.scratch.layer3_rn.weight)


def test_bare_state_dict_and_unexpected_keys(tmp_path):
    net = build_model(get_config("small"))
    sd = dict(net.state_dict())
    sd["downstream_head1.head_dynamic_mask.fc1.weight"] = torch.zeros(2, 2)
    path = tmp_path / "bare.pth"
    torch.save(sd, path)
    dst = build_model(get_config("small"))
    rep = load_checkpoint(dst, path)
    assert rep.unexpected == ["downstream_head1.head_dynamic_mask.fc1.weight"]
    assert rep.vis_loaded


def test_shape_mismatch_is_refused(tmp_path):
    net = build_model(get_config("small"))
    sd = dict(net.state_dict())
    sd["dec_blocks.1.mlp.fc1.weight"] = torch.zeros(3, 128)
    with pytest.raises(CheckpointError, match=r"dec_blocks\.1\.mlp\.fc1\.weight.*\(3, 128\).*\(512, 128\)"):
        load_state_dict_into(build_model(get_config("small")), sd)


def test_missing_keys_and_config_mismatch(tmp_path):
    net = build_model(get_config("small"))
    sd = {k: v for k, v in net.state_dict().items() if not k.startswith("enc_norm")}
    with pytest.raises(CheckpointError, match="enc_norm"):
        load_state_dict_into(build_model(get_config("small")), sd)
    args = parse_model_args(model_args_string(get_config("full")))
    assert args["enc_embed_dim"] == 1024 and args["dec_depth"] == 12
    with pytest.raises(CheckpointError, match="enc_embed_dim=1024"):
        load_state_dict_into(build_model(get_config("small")), net.state_dict(), args=args)


# The constructor string of naver/mast3r's README (MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric).
MAST3R = ("AsymmetricMASt3R(pos_embed='RoPE100', patch_embed_cls='ManyAR_PatchEmbed', img_size=(512, 512), "
          "head_type='catmlp+dpt', output_mode='pts3d+desc24', depth_mode=('exp', -inf, inf), "
          "conf_mode=('exp', 1, inf), enc_embed_dim=1024, enc_depth=24, enc_num_heads=16, dec_embed_dim=768, "
          "dec_depth=12, dec_num_heads=12, two_confs=True, desc_conf_mode=('exp', 0, inf))")
# PointSt3R's (the MASt3R string with the visibility head in output_mode, landscape_only left to the default).
POINTST3R = MAST3R.replace("pts3d+desc24'", "pts3d+desc24+vis'").replace(
    "desc_conf_mode=('exp', 0, inf))", "desc_conf_mode=('exp', 0, inf), landscape_only=False)")


def test_official_constructor_strings_are_honoured():
    from math import inf

    from pointst3r_net.checkpoint import check_args_against_config, model_config_overrides

    for s, vis in ((MAST3R, False), (POINTST3R, True)):
        args = parse_model_args(s)
        assert args["class"] == "AsymmetricMASt3R" and args["img_size"] == (512, 512)
        assert args["depth_mode"] == ("exp", -inf, inf) and args["output"]["vis"] is vis
        over = model_config_overrides(args)
        assert over == {"rope_freq": 100.0, "depth_mode": "exp", "conf_mode": ("exp", 1.0, inf),
                        "desc_conf_mode": ("exp", 0.0, inf)}
        cfg = get_config("full", has_vis=vis, **over)
        assert cfg == get_config("full", has_vis=vis)  # the defaults are MASt3R's
        check_args_against_config(args, cfg)
        check_args_against_config(args, get_config("full", height=288, **over))
    # Our own checkpoints' strings round-trip to the config that wrote them.
    for name in ("tiny", "small", "full"):
        cfg = get_config(name)
        assert get_config(name, **model_config_overrides(parse_model_args(model_args_string(cfg)))) == cfg


def _variant(old, new):
    assert old in MAST3R
    return parse_model_args(MAST3R.replace(old, new))


def test_variants_are_carried_into_the_config():
    from math import inf

    from pointst3r_net.checkpoint import model_config_overrides

    # desc_conf_mode left out: the official head uses conf_mode, i.e. 1 + exp.
    over = model_config_overrides(_variant(", desc_conf_mode=('exp', 0, inf)", ""))
    assert over["desc_conf_mode"] == ("exp", 1.0, inf)
    assert model_config_overrides(_variant("'RoPE100'", "'RoPE10'"))["rope_freq"] == 10.0
    assert model_config_overrides(_variant("('exp', -inf, inf)", "('square', -inf, inf)"))["depth_mode"] == "square"
    over = model_config_overrides(_variant("conf_mode=('exp', 1, inf)", "conf_mode=('sigmoid', 0, 1)"))
    assert over["conf_mode"] == ("sigmoid", 0.0, 1.0) and over["desc_conf_mode"] == ("exp", 0.0, inf)
    assert model_config_overrides(_variant("'ManyAR_PatchEmbed'", "'PatchEmbedDust3R'"))["rope_freq"] == 100.0


@pytest.mark.parametrize("old,new,named", [
    ("'RoPE100'", "'cosine'", "pos_embed='cosine'"),
    ("'catmlp+dpt'", "'dpt'", "head_type='dpt'"),
    ("two_confs=True", "two_confs=False", "two_confs=False"),
    ("('exp', -inf, inf)", "('exp', 0, inf)", "depth_mode=('exp', 0, inf)"),
    ("conf_mode=('exp', 1, inf)", "conf_mode=('tanh', 1, inf)", "conf_mode=('tanh', 1, inf)"),
    ("desc_conf_mode=('exp', 0, inf)", "desc_conf_mode=('sigmoid', 0, inf)", "desc_conf_mode"),
    ("'ManyAR_PatchEmbed'", "'PatchEmbed'", "patch_embed_cls='PatchEmbed'"),
    ("two_confs=True", "two_confs=True, wpose=False", "wpose"),
    ("two_confs=True", "two_confs=True, patch_size=14", "patch_size=14"),
    ("'pts3d+desc24'", "'pose24'", "output_mode"),
])
def test_unsupported_arguments_are_refused_by_name(old, new, named):
    from pointst3r_net.checkpoint import model_config_overrides

    with pytest.raises(CheckpointError, match=re.escape(named)):
        model_config_overrides(_variant(old, new))


def test_bad_strings_and_sizes_are_refused():
    from pointst3r_net.checkpoint import check_args_against_config, model_config_overrides

    for s in ("AsymmetricMASt3R(", "not a call", "AsymmetricMASt3R(24)", "M(depth_mode=foo)"):
        with pytest.raises(CheckpointError):
            parse_model_args(s)
    args = _variant("img_size=(512, 512)", "img_size=(224, 224)")
    with pytest.raises(CheckpointError, match=r"img_size=\(224, 224\).*512x384"):
        check_args_against_config(args, get_config("full", **model_config_overrides(args)))
    # A config that does not carry a checkpoint's argument is refused, not silently used.
    args = _variant(", desc_conf_mode=('exp', 0, inf)", "")
    with pytest.raises(CheckpointError, match="desc_conf_mode"):
        check_args_against_config(args, get_config("full"))


def test_desc_conf_mode_changes_what_the_network_computes():
    """The same weights under desc_conf_mode=('exp', 0, inf) and left out (= conf_mode, 1 + exp)."""
    from math import inf

    torch.manual_seed(0)
    a = build_model(get_config("tiny")).eval()
    b = build_model(get_config("tiny", desc_conf_mode=("exp", 1.0, inf))).eval()
    b.load_state_dict(a.state_dict())
    img = torch.rand(1, 3, 48, 64) * 2 - 1
    with torch.no_grad():
        ra, rb = a(img, img.flip(-1)), b(img, img.flip(-1))
    assert torch.allclose(rb["desc_conf1"], ra["desc_conf1"] + 1, atol=1e-5)
    assert torch.equal(ra["desc1"], rb["desc1"])


def test_half_weights_load_back_for_training(tmp_path):
    """`half` writes fp16 weights a run carries between machines: half the bytes, every key,
    `load_checkpoint` reads them back into fp32 parameters within fp16 rounding; it refuses an
    existing output, a missing or corrupt file and weights fp16 cannot hold."""
    from pointst3r_net.checkpoint import write_half

    torch.manual_seed(0)
    net = build_model(get_config("tiny")).eval()
    src = tmp_path / "snap.pth"
    torch.save({"model": net.state_dict(), "args": {"model": model_args_string(net.cfg)},
                "config": net.cfg.to_dict()}, src)
    dst = tmp_path / "snap.fp16.pth"
    n, size = write_half(src, dst)
    assert n == len(net.state_dict())
    assert size < 0.6 * src.stat().st_size
    sd, args = read_checkpoint(dst)
    assert all(v.dtype == torch.float16 for v in sd.values() if v.is_floating_point())
    back = build_model(get_config("tiny"))
    rep = load_checkpoint(back, dst)
    assert rep.missing == [] and rep.unexpected == []
    for (k, a), b in zip(net.state_dict().items(), back.state_dict().values()):
        assert b.dtype == a.dtype, k
        assert torch.allclose(a, b, rtol=1e-3, atol=1e-4), k
    x = torch.rand(1, 3, net.cfg.height, net.cfg.width)
    with torch.no_grad():
        d1 = net(x, x, pointmap=False)["desc1"]
        d2 = back.eval()(x, x, pointmap=False)["desc1"]
    assert (d1 - d2).abs().max().item() < 1e-2
    # into a meta-device model (the way `export` loads a checkpoint): fp32 parameters too
    meta = build_model(get_config("tiny"), device="meta")
    load_checkpoint(meta, dst)
    assert all(p.dtype == torch.float32 and not p.is_meta for p in meta.parameters())
    with torch.no_grad():
        d3 = meta.eval()(x, x, pointmap=False)["desc1"]
    assert torch.equal(d2, d3)
    with pytest.raises(CheckpointError, match="exists"):
        write_half(src, dst)
    with pytest.raises(CheckpointError, match="no such file"):
        write_half(tmp_path / "missing.pth", tmp_path / "m.pth")
    bad = tmp_path / "corrupt.pth"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt.pth"):
        write_half(bad, tmp_path / "c.pth")
    big = tmp_path / "big.pth"
    torch.save({"w": torch.tensor([1e6])}, big)
    with pytest.raises(CheckpointError, match="tensor w exceeds fp16"):
        write_half(big, tmp_path / "b.pth")
    nan = tmp_path / "nan.pth"
    torch.save({"w": torch.tensor([float("nan")])}, nan)
    with pytest.raises(CheckpointError, match="tensor w holds NaN"):
        write_half(nan, tmp_path / "n.pth")
    assert not (tmp_path / "b.pth").exists() and not (tmp_path / "n.pth").exists()
