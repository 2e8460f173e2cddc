import json
import time

import onnx
import pytest
import torch

from pointst3r_net.config import get_config
from pointst3r_net.export import export_bundle, main as export_main, verify_bundle
from pointst3r_net.model import build_model
from pointst3r_net.parity import bundle_parity


def _check_parity(res, rel):
    worst = {}
    for name, d in res["max_abs_diff"].items():
        bound = rel * max(1.0, res["max_abs_ref"][name])
        worst[name] = d
        assert d <= bound, f"{name}: max abs diff {d:.3g} > {bound:.3g}"
    print(json.dumps({k: [round(v, 9), round(res["max_abs_ref"][k], 4)] for k, v in res["max_abs_diff"].items()}))


def _boost_dpt(net, factor):
    """Random DPT outputs are ~0.05: scale the last conv so pts3d / conf are O(1) and parity means something."""
    with torch.no_grad():
        for h in (net.downstream_head1, net.downstream_head2):
            h.dpt.head[4].weight.mul_(factor)
    return net


def _check_bundle(out, cfg):
    meta = verify_bundle(out)
    assert meta["opset"] >= 17 and meta["precision"] == "fp32" and meta["desc_dim"] == 24
    assert meta["input"]["normalisation"] == "(rgb/255-0.5)/0.5"
    assert (meta["input"]["width"], meta["input"]["height"]) == (cfg.width, cfg.height)
    for g in ("encoder", "decoder", "pointmap"):
        info = meta["graphs"][g]
        assert info["file"] in meta["files"] and info["data"] in meta["files"]
        m = onnx.load(str(out / info["file"]), load_external_data=False)
        assert m.opset_import[0].version >= 17
        # weights live in the external data file
        assert sum(1 for t in m.graph.initializer if t.data_location == onnx.TensorProto.EXTERNAL) > 0
        assert (out / info["file"]).stat().st_size < 2_000_000
    return meta


def test_small_bundle_parity(tmp_path):
    cfg = get_config("small")
    torch.manual_seed(1)
    net = _boost_dpt(build_model(cfg).eval(), 300)
    out = tmp_path / "small"
    export_bundle(net, out)
    meta = _check_bundle(out, cfg)
    names = [o["name"] for o in meta["graphs"]["decoder"]["outputs"]]
    assert names == ["desc1", "desc_conf1", "vis1", "desc2", "desc_conf2", "vis2", "hooks1", "hooks2"]
    res = bundle_parity(net, out)
    assert res["max_abs_ref"]["pts3d1"] > 0.3
    _check_parity(res, 1e-4)


def test_cli_refuses_non_empty_out(tmp_path):
    (tmp_path / "x").write_text("keep me")
    with pytest.raises(SystemExit, match="not empty"):
        export_main(["--config", "small", "--out", str(tmp_path)])
    assert (tmp_path / "x").read_text() == "keep me"


def test_cli_with_checkpoint_no_vis(tmp_path):
    from pointst3r_net.checkpoint import official_state_dict
    cfg = get_config("small", has_vis=False)
    net = build_model(cfg)
    torch.save({"model": official_state_dict(net)}, tmp_path / "m.pth")
    export_main(["--config", "small", "--checkpoint", str(tmp_path / "m.pth"), "--out", str(tmp_path / "b"),
                 "--graphs", "decoder"])
    meta = json.loads((tmp_path / "b" / "model.json").read_text())
    assert meta["has_vis"] is False and meta["source"]["checkpoint"] == "m.pth"
    assert [o["name"] for o in meta["graphs"]["decoder"]["outputs"]] == [
        "desc1", "desc_conf1", "desc2", "desc_conf2", "hooks1", "hooks2"]


def test_full_size_random_bundle_parity(tmp_path):
    """Full-size (718M parameters) random model at 512x384: export + onnxruntime parity."""
    t0 = time.time()
    cfg = get_config("full")
    torch.manual_seed(2)
    net = _boost_dpt(build_model(cfg).eval(), 300)
    out = tmp_path / "full"
    export_bundle(net, out)
    t1 = time.time()
    meta = _check_bundle(out, cfg)
    assert meta["files"]["encoder.onnx.data"]["bytes"] > 1.1e9
    res = bundle_parity(net, out, threads=2)
    assert res["max_abs_ref"]["pts3d1"] > 0.3
    _check_parity(res, 1e-3)
    print(f"full export {t1 - t0:.0f}s, parity {time.time() - t1:.0f}s")


def test_cli_checkpoint_mismatch_is_a_clear_error(tmp_path):
    from pointst3r_net.checkpoint import model_args_string
    net = build_model(get_config("tiny"))
    torch.save({"model": net.state_dict(), "args": {"model": model_args_string(net.cfg)}}, tmp_path / "t.pth")
    with pytest.raises(SystemExit, match=r"enc_embed_dim=64 but config 'small' has 256"):
        export_main(["--config", "small", "--checkpoint", str(tmp_path / "t.pth"), "--out", str(tmp_path / "b")])
    assert not (tmp_path / "b").exists()


def test_small_bundle_parity_at_16_9(tmp_path):
    """A non-4:3 input (256x144, the small model's 16:9 size): export and onnxruntime parity."""
    cfg = get_config("small", width=256, height=144)
    torch.manual_seed(3)
    net = _boost_dpt(build_model(cfg).eval(), 300)
    out = tmp_path / "small169"
    export_bundle(net, out)
    meta = _check_bundle(out, cfg)
    assert meta["grid"] == {"rows": 9, "cols": 16, "tokens": 144}
    res = bundle_parity(net, out)
    _check_parity(res, 1e-4)


def test_cli_honours_the_checkpoint_arguments(tmp_path):
    """An official-format checkpoint without desc_conf_mode (so 1 + exp) and with RoPE10, exported
    at a 16:9 --size: the bundle computes what the constructor string says."""
    import argparse

    import numpy as np

    from pointst3r_net.checkpoint import model_args_string, official_state_dict
    from pointst3r_net.parity import ort_session

    cfg = get_config("tiny", width=64, height=32, rope_freq=10.0, desc_conf_mode=("exp", 1.0, float("inf")))
    torch.manual_seed(4)
    net = build_model(cfg).eval()
    s = model_args_string(cfg)
    assert "pos_embed='RoPE10'" in s and "desc_conf_mode=('exp', 1, inf)" in s
    s = s.replace(", desc_conf_mode=('exp', 1, inf)", "")
    torch.save({"model": official_state_dict(net), "args": argparse.Namespace(model=s)}, tmp_path / "m.pth")
    out = tmp_path / "b"
    export_main(["--config", "tiny", "--size", "64x32", "--checkpoint", str(tmp_path / "m.pth"), "--out", str(out)])
    meta = json.loads((out / "model.json").read_text())
    assert meta["config"]["desc_conf_mode"] == {"kind": "exp", "vmin": 1.0, "vmax": None}
    assert meta["config"]["rope_freq"] == 10.0 and meta["postprocess"]["desc_conf"] == "1+exp(x) (applied)"
    assert (meta["input"]["width"], meta["input"]["height"]) == (64, 32)
    res = bundle_parity(net, out)
    _check_parity(res, 1e-4)
    img = np.random.default_rng(0).uniform(-1, 1, (1, 3, 32, 64)).astype(np.float32)
    enc = ort_session(out / "encoder.onnx")
    t = enc.run(None, {enc.get_inputs()[0].name: img})[0]
    dec = ort_session(out / "decoder.onnx")
    outs = dict(zip([o.name for o in dec.get_outputs()], dec.run(None, {i.name: t for i in dec.get_inputs()})))
    assert outs["desc_conf1"].min() > 1.0


@pytest.mark.parametrize("bad,named", [("--size 64x30", "not a multiple of patch 16"), ("--size 64", "WIDTHxHEIGHT")])
def test_cli_refuses_bad_sizes(tmp_path, bad, named):
    with pytest.raises(SystemExit, match=named):
        export_main(["--config", "tiny", *bad.split(), "--out", str(tmp_path / "b")])
    assert not (tmp_path / "b").exists()
