"""ONNX bundle -> state dict (pointst3r_net.onnx_import): exact on a fresh export, and on the
committed default bundle a re-export of the imported weights computes what the bundle does."""
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from pointst3r_net.config import get_config
from pointst3r_net.export import export_bundle
from pointst3r_net.model import build_model
from pointst3r_net.onnx_import import ImportError_, import_bundle

MODELS = Path(__file__).resolve().parents[1]


def test_round_trip_is_exact(tmp_path):
    torch.manual_seed(1)
    net = build_model(get_config("tiny"), init="random")
    export_bundle(net, tmp_path / "b")
    got, rep = import_bundle(tmp_path / "b")
    unused = set(rep.untouched)
    assert unused and all(".refinenet4.resConfUnit1." in k for k in unused)
    sd, gd = net.state_dict(), got.state_dict()
    for k in sd:
        if k not in unused:
            assert torch.equal(sd[k], gd[k]), k
    assert rep.recovered == sum(v.numel() for k, v in net.named_parameters() if k not in unused)


def test_equal_tensors_deduplicated_by_the_exporter(tmp_path):
    """The training initialisation makes view 2 a copy of view 1: the exporter stores those
    tensors once (Identity nodes); the import still fills both views."""
    torch.manual_seed(2)
    net = build_model(get_config("tiny"), init="train")
    export_bundle(net, tmp_path / "b")
    got, rep = import_bundle(tmp_path / "b")
    for k, v in net.state_dict().items():
        if k not in rep.untouched:
            assert torch.equal(v, got.state_dict()[k]), k


def _run(bundle: Path, feeds: dict, graphs) -> dict:
    import onnxruntime as ort

    meta = json.loads((bundle / "model.json").read_text())
    out = {}
    for g in graphs:
        s = ort.InferenceSession(str(bundle / meta["graphs"][g]["file"]), providers=["CPUExecutionProvider"])
        names = [o.name for o in s.get_outputs()]
        out.update(zip(names, s.run(None, {i.name: feeds[i.name] for i in s.get_inputs()})))
    return out


def test_committed_bundle_reexports_identically(tmp_path):
    bundle = MODELS / "pointst3r-small"
    net, rep = import_bundle(bundle)
    assert rep.recovered > 0.98 * rep.params
    export_bundle(net, tmp_path / "again")
    rng = np.random.default_rng(0)
    img = rng.uniform(-1, 1, (1, 3, 192, 256)).astype(np.float32)
    a = _run(bundle, {"image": img}, ["encoder"])
    b = _run(tmp_path / "again", {"image": img}, ["encoder"])
    np.testing.assert_array_equal(a["tokens"], b["tokens"])
    t2 = a["tokens"][:, ::-1].copy()
    a = _run(bundle, {"tokens1": a["tokens"], "tokens2": t2}, ["decoder"])
    b = _run(tmp_path / "again", {"tokens1": b["tokens"], "tokens2": t2}, ["decoder"])
    for k in ("desc1", "desc2", "vis1", "desc_conf1", "hooks2"):
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-6, err_msg=k)


def test_refusals(tmp_path):
    with pytest.raises(ImportError_, match="model.json: missing"):
        import_bundle(tmp_path)
    with pytest.raises(ImportError_, match="'precision' is 'int8'"):
        import_bundle(MODELS / "pointst3r-small-int8")
    torch.manual_seed(3)
    export_bundle(build_model(get_config("tiny"), init="random"), tmp_path / "b")
    bad = tmp_path / "bad"
    shutil.copytree(tmp_path / "b", bad)
    (bad / "decoder.onnx").write_bytes(b"not a protobuf")
    with pytest.raises(ImportError_, match="decoder.onnx"):
        import_bundle(bad)
    m = json.loads((tmp_path / "b" / "model.json").read_text())
    m["config"]["name"] = "huge"
    (bad / "model.json").write_text(json.dumps(m))
    with pytest.raises(ImportError_, match="config.name"):
        import_bundle(bad)
    m["config"]["name"] = "tiny"
    m["config"]["conf_mode"] = {"kind": "exp", "vmin": 1.0}
    (bad / "model.json").write_text(json.dumps(m))
    with pytest.raises(ImportError_, match="config.conf_mode"):
        import_bundle(bad)


def test_confidence_modes_read_back(tmp_path):
    """model.json writes a confidence mode as {kind, vmin, vmax} (null: unbounded); the import
    gives back the exported config's tuples, bounded or not."""
    torch.manual_seed(4)
    cfg = get_config("tiny", conf_mode=("sigmoid", 0.5, 3.0))
    export_bundle(build_model(cfg, init="random"), tmp_path / "b")
    m = json.loads((tmp_path / "b" / "model.json").read_text())
    assert m["config"]["conf_mode"] == {"kind": "sigmoid", "vmin": 0.5, "vmax": 3.0}
    assert m["config"]["desc_conf_mode"]["vmax"] is None
    got, _ = import_bundle(tmp_path / "b")
    assert got.cfg.conf_mode == ("sigmoid", 0.5, 3.0)
    assert got.cfg.desc_conf_mode == cfg.desc_conf_mode
