"""Weights back out of an fp32 model bundle: ONNX -> state dict under the official key names.

    python -m pointst3r_net import-bundle --bundle models/pointst3r-small --out runs/warm.pth

The training checkpoints are not committed (a new machine keeps nothing else), but the
committed bundle holds every trained weight: this turns it back into a checkpoint for
`train --init X.pth --train-encoder` (a warm start) or any PyTorch use.

The exporter folds parameter-only operations into new initializers (a Linear's weight stored
transposed for its MatMul, the local-feature head's fc2 split into sub-pixel rows and
reordered, see `Head.local_export`), so initializer names do not all name parameters. Instead
of decoding each pattern, the importer *probes* the exporter: it exports the same architecture
with every parameter element set to its own global index (exact in float32 below 2^24
elements), so every element of every initializer of the probe names the parameter element it
was copied from. Pairing the probe's initializers with the bundle's by position in the graph
(same node, same input slot; the graphs must have the same topology) gives each bundle value
its destination. A value claimed twice must agree (tied copies); an initializer that is
not a pure copy of parameters (RoPE tables, interpolation matrices, scalars: told apart by a
second probe holding the indices counted from the end) is left alone;
parameters no graph reads (`refinenet4.resConfUnit1`, unused by design) keep the training
initialisation and are reported. The result is checked by the caller's tests by re-exporting
it and comparing every graph output with the bundle's.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .config import NetConfig, get_config

GRAPHS = ("encoder", "decoder", "pointmap")
MAX_PROBE = 1 << 24  # float32 holds every integer below this exactly


class ImportError_(ValueError):
    """A bundle that cannot be imported (named file and field)."""


@dataclass
class ImportReport:
    params: int = 0
    recovered: int = 0
    untouched: list = field(default_factory=list)  # parameter names no graph reads
    skipped_initializers: int = 0

    def summary(self) -> str:
        s = f"recovered {self.recovered:,} of {self.params:,} parameter values"
        if self.untouched:
            s += f"; {len(self.untouched)} tensors read by no graph keep the initialisation ({', '.join(self.untouched[:4])}{', ...' if len(self.untouched) > 4 else ''})"
        return s


def _config_from_meta(meta: dict, path: Path) -> NetConfig:
    c = meta.get("config")
    if not isinstance(c, dict) or "name" not in c:
        raise ImportError_(f"{path}: field 'config' missing or without 'name'")
    try:
        base = get_config(c["name"])
    except ValueError as e:
        raise ImportError_(f"{path}: field 'config.name': {e}") from e
    fields = {k: (tuple(v) if isinstance(v, list) else v) for k, v in c.items()
              if k in base.__dataclass_fields__ and k != "name"}
    try:
        for k in ("conf_mode", "desc_conf_mode"):
            if k in c:
                fields[k] = NetConfig.mode_from_json(c[k], f"config.{k}")
        return get_config(c["name"], **fields)
    except (TypeError, ValueError) as e:
        raise ImportError_(f"{path}: field 'config': {e}") from e


def _load_graph(path: Path):
    import onnx
    from onnx import numpy_helper

    try:
        m = onnx.load(str(path), load_external_data=True)
    except Exception as e:  # onnx raises DecodeError / OSError / ValidationError variants
        raise ImportError_(f"{path}: unreadable ONNX file ({e})") from e
    inits = {}
    for t in m.graph.initializer:
        try:
            inits[t.name] = numpy_helper.to_array(t, base_dir=str(path.parent))
        except Exception as e:
            raise ImportError_(f"{path}: initializer '{t.name}' unreadable ({e})") from e
    return m.graph, inits


def _nodes(graph, inits) -> list:
    """[(op type, [input names])] with the exporter's de-duplication undone: torch stores equal
    tensors once and feeds the other uses through `Identity` nodes; those are dropped and their
    consumers read the initializer itself, so graphs with and without equal tensors compare."""
    alias = {}
    nodes = []
    for node in graph.node:
        if node.op_type == "Identity" and len(node.input) == 1 and (node.input[0] in inits or node.input[0] in alias):
            alias[node.output[0]] = alias.get(node.input[0], node.input[0])
            continue
        nodes.append((node.op_type, [alias.get(i, i) for i in node.input]))
    return nodes


def _slots(nodes, inits) -> list:
    """(node index, op type, input slot) -> initializer name, in graph order."""
    out = []
    for ni, (op, inputs) in enumerate(nodes):
        for si, name in enumerate(inputs):
            if name in inits:
                out.append(((ni, op, si), name))
    return out


def import_bundle(bundle, *, verbose: bool = False):
    """-> (PointSt3RNet with the bundle's weights, ImportReport). fp32 bundles only."""
    from .export import export_bundle
    from .model import build_model

    bundle = Path(bundle)
    mj = bundle / "model.json"
    if not mj.is_file():
        raise ImportError_(f"{mj}: missing (not a model bundle)")
    try:
        meta = json.loads(mj.read_text())
    except json.JSONDecodeError as e:
        raise ImportError_(f"{mj}: not JSON ({e})") from e
    if meta.get("precision") != "fp32":
        raise ImportError_(f"{mj}: field 'precision' is {meta.get('precision')!r}: only fp32 bundles hold the "
                           "weights exactly (import the fp32 bundle the variant was made from)")
    cfg = _config_from_meta(meta, mj)
    graphs = meta.get("graphs") or {}
    missing = [g for g in GRAPHS if g not in graphs]
    if missing:
        raise ImportError_(f"{mj}: field 'graphs' lacks {missing}: all three graphs are needed")
    net = build_model(cfg)
    names = [k for k, _ in net.named_parameters()]
    sizes = [p.numel() for _, p in net.named_parameters()]
    total = int(sum(sizes))
    if total >= MAX_PROBE:
        raise ImportError_(f"{mj}: {total:,} parameters: the index probe supports fewer than 2^24")
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    flat = np.full(total, np.nan, np.float64)
    rep = ImportReport(params=total)
    with tempfile.TemporaryDirectory() as td:
        # two probes: A holds each element's index, B the index counted from the end. An
        # initializer is a copy of parameters iff A + B == total - 1 everywhere; constants
        # that do not come from parameters (RoPE tables, the upsampling matrix, scalars) are
        # the same in both probes and fail the test.
        probes = {}
        for tag, rev in (("a", False), ("b", True)):
            probe = build_model(cfg)
            with torch.no_grad():
                for p, o in zip(probe.parameters(), offsets[:-1]):
                    ix = torch.arange(o, o + p.numel(), dtype=torch.float64)
                    p.copy_(((total - 1 - ix) if rev else ix).reshape(p.shape).float())
            export_bundle(probe, Path(td) / tag, name="import-probe")
            probes[tag] = Path(td) / tag
        for g in GRAPHS:
            ag, ainit = _load_graph(probes["a"] / f"{g}.onnx")
            _, binit_p = _load_graph(probes["b"] / f"{g}.onnx")
            bpath = bundle / graphs[g]["file"]
            bg, binit = _load_graph(bpath)
            an, bn_ = _nodes(ag, ainit), _nodes(bg, binit)
            ps, bs = _slots(an, ainit), _slots(bn_, binit)
            if [op for op, _ in an] != [op for op, _ in bn_] or [x for x, _ in ps] != [x for x, _ in bs]:
                raise ImportError_(f"{bpath}: graph topology differs from what this exporter writes for config "
                                   f"'{cfg.name}' (written by another exporter version?)")
            for (_, pn), (_, bn) in zip(ps, bs):
                a, c, b = ainit[pn], binit_p.get(pn), binit[bn]
                if c is None or a.shape != c.shape:
                    raise ImportError_(f"{bpath}: the two probes disagree on initializer '{pn}' (exporter not deterministic)")
                if a.shape != b.shape:
                    raise ImportError_(f"{bpath}: initializer '{bn}' has shape {b.shape}, expected {a.shape}")
                if a.dtype != np.float32 or b.dtype != np.float32 or a.size == 0:
                    continue
                ia, ic = a.astype(np.float64).ravel(), c.astype(np.float64).ravel()
                if not (np.all(ia + ic == total - 1) and np.any(ia != ic)):
                    rep.skipped_initializers += 1
                    continue
                ii = ia.astype(np.int64)
                vals = b.astype(np.float64).ravel()
                prev = flat[ii]
                clash = ~np.isnan(prev) & (prev != vals)
                if clash.any():
                    raise ImportError_(f"{bpath}: initializer '{bn}' disagrees with another copy of the same "
                                       f"weights ({int(clash.sum())} values)")
                flat[ii] = vals
    sd = net.state_dict()
    with torch.no_grad():
        for k, n, o in zip(names, sizes, offsets[:-1]):
            seg = flat[o:o + n]
            got = ~np.isnan(seg)
            if not got.any():
                rep.untouched.append(k)
                continue
            if not got.all():
                raise ImportError_(f"{bundle}: parameter '{k}' only partly present in the graphs "
                                   f"({int(got.sum())} of {n} values)")
            sd[k].copy_(torch.from_numpy(seg.astype(np.float32)).reshape(sd[k].shape))
            rep.recovered += n
    if verbose:
        print(rep.summary())
    return net, rep


def main(argv=None):
    from .checkpoint import model_args_string

    ap = argparse.ArgumentParser(prog="python -m pointst3r_net import-bundle",
                                 description="fp32 model bundle -> PyTorch checkpoint (official key names)")
    ap.add_argument("--bundle", required=True)
    ap.add_argument("--out", required=True, help="checkpoint to write (.pth); refused if it exists")
    a = ap.parse_args(argv)
    out = Path(a.out)
    if out.exists():
        raise SystemExit(f"error: {out} exists: choose another --out")
    try:
        net, rep = import_bundle(a.bundle)
    except ImportError_ as e:
        raise SystemExit(f"error: {e}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(out.suffix + ".tmp")
    torch.save({"model": net.state_dict(), "args": {"model": model_args_string(net.cfg)},
                "config": net.cfg.to_dict(), "source": {"bundle": str(a.bundle)}}, tmp)
    tmp.replace(out)
    print(f"{rep.summary()}\nwrote {out}")


if __name__ == "__main__":
    main()
