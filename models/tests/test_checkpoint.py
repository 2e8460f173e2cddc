import argparse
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
