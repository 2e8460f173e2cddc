"""Train / fine-tune PointSt3R on a pointst3r-synth dataset.

  python -m pointst3r_net train --data SYNTH_DIR --out RUN_DIR [--config small] [--init CKPT]

Pairs: a random video, a temporal stride drawn with probability growing linearly with the stride
(default strides 10,30,...,170; short videos use 9 strides spread over 1..T-1), random order.
Augmentation: random crop (70-100 %, model aspect ratio) resized to the input size, colour jitter.
Losses: see losses.py. Checkpoints (RUN_DIR/last.pth, every --save-every steps and at the end)
hold the model under the official key names plus optimiser, step and loss history; --resume
continues from RUN_DIR/last.pth bit-for-bit (every step's randomness derives from (seed, step)).
RUN_DIR/loss.png and RUN_DIR/losses.jsonl record the loss curve.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch

from .checkpoint import load_checkpoint, model_args_string, read_checkpoint, load_state_dict_into
from .config import get_config
from .data import SynthDataset, load_pair
from .planes import PhotoPlanes
from .losses import LossConfig, total_loss
from .model import PointSt3RNet, build_model, normalise_image

DEFAULT_STRIDES = "10,30,50,70,90,110,130,150,170"


def make_batch(ds, step_rng, cfg, batch_size, strides, augment, fixed=None, crop=None, stride_weights="linear",
               teacher=None, shift=0.0, scale_jitter=1.0, same_frame=0.0, pools=None, photos=None):
    """`pools` = (share, videos with teacher maps, videos without): each pair's video is drawn
    from the first list with probability `share`, else from the second (`train --teacher-share`).
    `photos` = (share, planes.PhotoPlanes): that share of the pairs is a photograph on a plane
    seen by two cameras instead of a video's frame pair (`train --photos`)."""
    items = []
    for b in range(batch_size):
        if fixed is None and photos is not None and step_rng.random() < photos[0]:
            items.append(photos[1].load_pair(step_rng, cfg.width, cfg.height, crop=crop, augment=augment))
        elif fixed is None and pools is not None:
            share, with_maps, without = pools
            pool = with_maps if (step_rng.random() < share or not without) else without
            vid = pool[int(step_rng.integers(len(pool)))]
            items.append(load_pair(ds, step_rng, cfg.width, cfg.height, strides, augment=augment, vid=vid, crop=crop,
                                   stride_weights=stride_weights, teacher=teacher, shift=shift,
                                   scale_jitter=scale_jitter, same_frame=same_frame))
        elif fixed is not None:
            vid, i, j = fixed[b % len(fixed)]
            items.append(load_pair(ds, step_rng, cfg.width, cfg.height, strides, augment=augment, vid=vid, ij=(i, j),
                                   crop=crop, stride_weights=stride_weights, teacher=teacher, shift=shift,
                                   scale_jitter=scale_jitter, same_frame=same_frame))
        else:
            items.append(load_pair(ds, step_rng, cfg.width, cfg.height, strides, augment=augment, crop=crop,
                                   stride_weights=stride_weights, teacher=teacher, shift=shift,
                                   scale_jitter=scale_jitter, same_frame=same_frame))
    img1 = torch.from_numpy(np.stack([it["img1"] for it in items])).permute(0, 3, 1, 2)
    img2 = torch.from_numpy(np.stack([it["img2"] for it in items])).permute(0, 3, 1, 2)
    batch = {"img1": normalise_image(img1), "img2": normalise_image(img2)}
    for k in ("pts1", "pts2"):
        batch[k] = torch.from_numpy(np.stack([it[k] for it in items]))
    for k in ("valid1", "valid2", "vis1", "vis2"):
        batch[k] = torch.from_numpy(np.stack([it[k] for it in items]))
    for k in ("m1", "m2", "mdyn", "m2xy"):
        batch[k] = [it[k] for it in items]
    batch["meta"] = [it["meta"] for it in items]
    if teacher is not None or any("teach1" in it for it in items):
        # per item: a frame of a video without teacher maps has None (no distillation term)
        for k in ("teach1", "teach2"):
            batch[k] = [torch.from_numpy(it[k]) if k in it else None for it in items]
    return batch


def parse_crop(text, cfg):
    """'WxH' (model pixels, multiples of the patch, at most the input size) -> (W, H); '' -> None."""
    if not text:
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"error: --crop {text!r}: expected WxH, e.g. 128x96")
    if w <= 0 or h <= 0 or w % cfg.patch or h % cfg.patch or w > cfg.width or h > cfg.height:
        raise SystemExit(f"error: --crop {text!r}: width and height must be positive multiples of the patch "
                         f"({cfg.patch}) and at most the input size {cfg.width}x{cfg.height}")
    return (w, h)


def step_plan(step, args, crop):
    """What step `step` trains on: (crop or None for full size, run the pointmap heads?). With
    --full-every N every N-th step of the crop phase is full size too."""
    n = getattr(args, "full_every", 0)
    c = crop if (crop is not None and step < args.crop_steps and not (n and step % n == n - 1)) else None
    pm = args.pointmap_every > 0 and step % args.pointmap_every == 0
    return c, pm


def dyn_ratio_at(step, args):
    """The dynamic share r of the positives at `step`: --dyn-ratio-start for the first
    --dyn-ratio-steps steps (a curriculum), --dyn-ratio after."""
    if args.dyn_ratio_start is not None and step < args.dyn_ratio_steps:
        return args.dyn_ratio_start
    return args.dyn_ratio


class Prefetcher:
    """Builds step s+1's batch in a background thread while step s computes (numpy, PIL and
    the correspondence maths release the GIL for most of their time). Every batch still
    derives from its own (seed, step) generator, so results do not depend on the timing."""

    def __init__(self, build, start, stop):
        from concurrent.futures import ThreadPoolExecutor

        self.build, self.stop = build, stop
        self.pool = ThreadPoolExecutor(max_workers=1)
        self.next = self.pool.submit(build, start) if start < stop else None

    def get(self, step):
        out = self.next.result()
        self.next = self.pool.submit(self.build, step + 1) if step + 1 < self.stop else None
        return out

    def close(self):
        self.pool.shutdown(wait=True, cancel_futures=True)


def lr_at(step, total, lr, lr_min, warmup):
    if step < warmup:
        return lr * (step + 1) / warmup
    p = (step - warmup) / max(1, total - warmup)
    return lr_min + 0.5 * (lr - lr_min) * (1 + math.cos(math.pi * min(1.0, p)))


def plot_losses(history, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    steps = [h["step"] for h in history]
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for key in ("total", "conf_regr", "match_static", "match_dynamic", "vis"):
        ax.plot(steps, [h[key] for h in history], label=key)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title("PointSt3R training loss")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


class Ema:
    """Exponential moving average of the network's weights (`--ema DECAY`): after every
    optimiser step, `avg = d * avg + (1 - d) * weights` for every floating-point entry of the
    state dict, with `d = min(DECAY, (1 + n) / (10 + n))` after the run's n-th update so early
    averages are not dominated by the starting weights. Kept in float32 beside the network
    (14.6 M parameters of `small`: 58 MB), saved in `last.pth` for --resume and written as
    RUN_DIR/ema_<step>.pth beside each snapshot (same layout, so export and the learning curve
    read it like any snapshot)."""

    def __init__(self, net, decay: float, state=None, updates: int = 0):
        self.decay = float(decay)
        self.updates = int(updates)
        src = state if state is not None else net.state_dict()
        self.avg = {k: v.detach().clone().float() for k, v in src.items() if v.is_floating_point()}

    @torch.no_grad()
    def update(self, net):
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        self.updates += 1
        for k, v in net.state_dict().items():
            if k in self.avg:
                self.avg[k].mul_(d).add_(v.detach().float(), alpha=1 - d)

    def state_dict(self, net):
        """The averaged weights in the network's own state-dict layout (non-float entries as the
        network has them)."""
        return {k: (self.avg[k].to(v.dtype) if k in self.avg else v) for k, v in net.state_dict().items()}


def save_ckpt(path, net, opt, step, history, args_dict, proj=None, ema=None):
    """`proj`: the regression term's learned map, kept for --resume under "regress_proj" (a
    training device only: never exported). `ema`: the weight average (--ema), under "ema" with
    its update count."""
    tmp = Path(str(path) + ".tmp")
    ck = {"model": net.state_dict(), "args": {"model": model_args_string(net.cfg)},
          "config": net.cfg.to_dict(), "optimizer": opt.state_dict(), "step": step,
          "history": history, "train_args": args_dict}
    if proj is not None:
        ck["regress_proj"] = proj.state_dict()
    if ema is not None:
        ck["ema"] = {"weights": ema.avg, "updates": ema.updates, "decay": ema.decay}
    torch.save(ck, tmp)
    os.replace(tmp, path)


def train(args) -> dict:
    torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available()
                          else "cpu" if args.device == "auto" else args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit(f"error: --device {args.device}: CUDA is not available in this torch build / machine")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ds = SynthDataset(args.data, packed=args.packed)
    cfg = get_config(args.config, has_vis=not args.no_vis)
    torch.manual_seed(args.seed)
    net = build_model(cfg)
    if args.init:
        rep = load_checkpoint(net, args.init)
        print(rep.summary())
    freeze = args.freeze_encoder if args.freeze_encoder is not None else bool(args.init)
    only = tuple(x for x in args.train_only.split(",") if x)
    for n, p in net.named_parameters():
        if freeze and n.startswith(("patch_embed", "enc_blocks", "enc_norm")):
            p.requires_grad_(False)
        if only and not n.startswith(only):
            p.requires_grad_(False)
    if only and not any(p.requires_grad for p in net.parameters()):
        raise SystemExit(f"error: --train-only {args.train_only!r} matches no parameter")
    net.to(device)
    params = [p for p in net.parameters() if p.requires_grad]
    photos = None
    if args.photos:
        if not 0 < args.photo_share <= 1:
            raise SystemExit(f"error: --photo-share {args.photo_share}: must be a share in (0, 1]")
        if not 0 <= args.photo_still <= 1:
            raise SystemExit(f"error: --photo-still {args.photo_still}: must be a share in [0, 1]")
        photos = (args.photo_share, PhotoPlanes(args.photos, ds.rel, ds.abs, teacher=args.photo_teacher,
                                                still=args.photo_still))
    elif args.photo_share or args.photo_teacher or args.photo_still:
        raise SystemExit("error: --photo-share, --photo-still and --photo-teacher need --photos")
    if args.photo_teacher and args.w_regress <= 0 and args.w_distill <= 0:
        raise SystemExit("error: --photo-teacher given but --w-regress and --w-distill are 0: nothing would use it")
    teacher = None
    if args.teacher:
        from .teacher import TeacherMaps

        teacher = TeacherMaps(args.teacher, ds)
        if args.w_distill <= 0 and args.w_regress <= 0 and args.teacher_share is None:
            raise SystemExit("error: --teacher given but --w-distill and --w-regress are 0 and no --teacher-share: "
                             "nothing would use it")
    elif args.w_distill > 0 or args.teacher_share is not None:
        raise SystemExit("error: --w-distill and --teacher-share need --teacher")
    elif args.w_regress > 0 and not args.photo_teacher:
        raise SystemExit("error: --w-regress: need --teacher or --photo-teacher")
    # the regression's target channels: the video teacher's, the photo teacher's, both the same
    teach_channels = teacher.channels if teacher is not None else None
    if args.photo_teacher:
        pc = photos[1].channels
        if teach_channels is not None and pc != teach_channels:
            raise SystemExit(f"error: --photo-teacher has {pc} channels, --teacher {teach_channels}: they must agree")
        teach_channels = pc
    pools = None
    if args.teacher_share is not None:
        if not 0 <= args.teacher_share <= 1:
            raise SystemExit(f"error: --teacher-share {args.teacher_share}: must be a share in [0, 1]")
        with_maps = teacher.videos_with_maps(ds.videos)
        if not with_maps:
            raise SystemExit(f"error: --teacher-share: {args.teacher} has maps for none of the videos of {args.data}")
        mapped = set(with_maps)
        pools = (args.teacher_share, with_maps, [v for v in ds.videos if v not in mapped])
    proj = None
    if args.w_regress > 0 and args.regress_proj == "linear":
        # a learned linear map from the student's descriptors to the teacher's channels, started
        # orthonormal (a rotation when the sizes match), trained faster than the network
        g = torch.Generator().manual_seed(args.seed)
        proj = torch.nn.Linear(cfg.local_feat_dim, teach_channels, bias=False)
        with torch.no_grad():
            proj.weight.copy_(torch.nn.init.orthogonal_(torch.empty_like(proj.weight), generator=g))
        proj.to(device)
    elif args.w_regress > 0 and teach_channels != cfg.local_feat_dim:
        raise SystemExit(f"error: --regress-proj none needs as many teacher channels ({teach_channels}) as "
                         f"descriptor channels ({cfg.local_feat_dim})")
    groups = [{"params": params, "lr_scale": 1.0}]
    if proj is not None:
        groups.append({"params": list(proj.parameters()), "lr_scale": args.regress_proj_lr_scale, "weight_decay": 0.0})
    opt = torch.optim.AdamW(groups, lr=args.lr, weight_decay=args.weight_decay, betas=(0.9, 0.95))
    lcfg = LossConfig(npos=args.npos, dyn_ratio=args.dyn_ratio, temperature=args.temperature,
                      w_static=args.w_static, w_dynamic=args.w_dynamic, w_vis=args.w_vis,
                      match_conf=not args.no_match_conf, match_conf_alpha=args.match_conf_alpha,
                      w_dense=args.w_dense, dense_temperature=args.dense_temperature,
                      dense_queries=args.dense_queries, w_distill=args.w_distill,
                      distill_temperature=args.distill_temperature,
                      distill_teacher_temperature=args.distill_teacher_temperature,
                      distill_queries=args.distill_queries, w_regress=args.w_regress)
    strides = [int(s) for s in args.strides.split(",")]
    start, history = 0, []
    last = out / "last.pth"
    if not 0 <= args.ema < 1:
        raise SystemExit(f"error: --ema {args.ema}: the decay must be in [0, 1) (0 = off)")
    ema = Ema(net, args.ema) if args.ema else None
    if args.resume:
        if not last.is_file():
            raise SystemExit(f"error: --resume but {last} does not exist")
        ck = torch.load(last, map_location=device, weights_only=True)
        load_state_dict_into(net, ck["model"])
        if proj is not None:
            if "regress_proj" not in ck:
                raise SystemExit(f"error: --resume: {last} has no 'regress_proj' (written without --w-regress)")
            proj.load_state_dict(ck["regress_proj"])
        opt.load_state_dict(ck["optimizer"])
        start, history = int(ck["step"]), list(ck["history"])
        if args.ema:
            if "ema" not in ck:
                raise SystemExit(f"error: --resume --ema: {last} has no 'ema' (written without --ema)")
            ema = Ema(net, args.ema, state=ck["ema"]["weights"], updates=ck["ema"]["updates"])
        print(f"resumed from {last} at step {start}")
    elif last.exists() and not args.force:
        raise SystemExit(f"error: {last} exists: use --resume to continue or --force to start over")
    fixed = None
    if args.overfit:
        rng0 = np.random.default_rng([args.seed, 0])
        b0 = make_batch(ds, rng0, cfg, args.batch, strides, augment=False)
        fixed = b0["meta"]
    crop = parse_crop(args.crop, cfg)
    if not args.shift >= 0:
        raise SystemExit(f"error: --shift {args.shift}: must be at least 0 (model pixels)")
    if not args.scale_jitter >= 1:
        raise SystemExit(f"error: --scale-jitter {args.scale_jitter}: must be at least 1")
    if args.full_every < 0:
        raise SystemExit(f"error: --full-every {args.full_every}: must be at least 0")
    if not 0 <= args.same_frame <= 1:
        raise SystemExit(f"error: --same-frame {args.same_frame}: must be a share in [0, 1]")
    # the maps are resampled per pair only when a loss reads them (a control run with
    # --teacher-share alone draws the same pairs without paying for them)
    maps_teacher = teacher if (args.w_distill > 0 or args.w_regress > 0) else None

    def build(step):
        rng = np.random.default_rng([args.seed, step])
        c, _ = step_plan(step, args, crop)
        b = make_batch(ds, rng, cfg, args.batch, strides, augment=(not args.no_aug) and fixed is None, fixed=fixed,
                       crop=c, stride_weights=args.stride_weights, teacher=maps_teacher, shift=args.shift,
                       scale_jitter=args.scale_jitter, same_frame=args.same_frame, pools=pools, photos=photos)
        return rng, b

    net.train()
    # training time is cumulative over --resume (the log's `time` is the run's CPU wall time)
    t0 = time.time() - (float(history[-1].get("time", 0.0)) if history else 0.0)
    # a fresh run (not --resume) starts a fresh log
    log_f = open(out / "losses.jsonl", "a" if args.resume else "w")
    pre = Prefetcher(build, start, args.steps) if args.prefetch else None
    autocast = (torch.autocast(device.type, dtype=torch.bfloat16) if args.bf16 else None)
    for step in range(start, args.steps):
        rng, batch = pre.get(step) if pre else build(step)
        torch.manual_seed(args.seed * 1_000_003 + step)
        _, run_pm = step_plan(step, args, crop)
        lcfg.dyn_ratio = dyn_ratio_at(step, args)
        batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
        for k in ("teach1", "teach2"):
            if k in batch:
                batch[k] = [v.to(device) if v is not None else None for v in batch[k]]
        for g in opt.param_groups:
            g["lr"] = lr_at(step, args.steps, args.lr, args.lr_min, args.warmup) * g.get("lr_scale", 1.0)
        if autocast is not None:
            with autocast:
                pred = net(batch["img1"], batch["img2"], pointmap=run_pm)
            pred = {k: v.float() for k, v in pred.items()}
        else:
            pred = net(batch["img1"], batch["img2"], pointmap=run_pm)
        loss, logs = total_loss(pred, batch, lcfg, rng, proj)
        if not torch.isfinite(loss):
            raise RuntimeError(f"non-finite loss at step {step}: {logs}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params + (list(proj.parameters()) if proj is not None else []), args.clip)
        opt.step()
        if ema is not None:
            ema.update(net)
        logs.update(step=step, lr=opt.param_groups[0]["lr"], time=round(time.time() - t0, 2),
                    pairs=(step + 1) * args.batch, size=list(batch["img1"].shape[-2:][::-1]),
                    pointmap=bool(run_pm), dyn_ratio=lcfg.dyn_ratio)
        history.append(logs)
        log_f.write(json.dumps(logs) + "\n")
        log_f.flush()
        if step % args.log_every == 0 or step == args.steps - 1:
            # The pointmap heads run every --pointmap-every steps; on the others there is no
            # regression term (logged as NaN in losses.jsonl), printed as "-".
            regr = logs["conf_regr"]
            regr = "-" if regr != regr else f"{regr:.4f}"
            print(f"step {step} loss {logs['total']:.4f} regr {regr} "
                  f"mS {logs['match_static']:.3f} mD {logs['match_dynamic']:.3f} vis {logs['vis']:.3f} "
                  + (f"rg {logs['regress']:.3f} " if "regress" in logs else "") +
                  f"t {logs['time']:.0f}s", flush=True)
        if (step + 1) % args.save_every == 0 or step == args.steps - 1:
            save_ckpt(last, net, opt, step + 1, history, vars(args), proj, ema)
            plot_losses(history, out / "loss.png")
        if args.snapshot_every and (step + 1) % args.snapshot_every == 0:
            # weights only (no optimiser): the learning-curve points (models/tools/learning_curve.py)
            kinds = [("snap", net.state_dict())] + ([("ema", ema.state_dict(net))] if ema is not None else [])
            for kind, weights in kinds:
                snap = out / f"{kind}_{step + 1:06d}.pth"
                tmp = Path(str(snap) + ".tmp")
                torch.save({"model": weights, "args": {"model": model_args_string(net.cfg)},
                            "config": net.cfg.to_dict(), "step": step + 1, "pairs": (step + 1) * args.batch,
                            "time": round(time.time() - t0, 1)}, tmp)
                os.replace(tmp, snap)
    log_f.close()
    if pre:
        pre.close()
    if start >= args.steps:
        plot_losses(history, out / "loss.png")
    return {"history": history, "out": str(out)}


def build_parser():
    ap = argparse.ArgumentParser(prog="python -m pointst3r_net train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="pointst3r-synth dataset root (dataset.json)")
    ap.add_argument("--out", required=True, help="run directory (checkpoints, loss curve)")
    ap.add_argument("--packed", help="packed copy of --data (python -m pointst3r_net pack): mmap reads, no PNG decoding")
    ap.add_argument("--config", default="small", choices=["small", "full", "tiny"])
    ap.add_argument("--init", help="initial weights (MASt3R/PointSt3R .pth); freezes the encoder by default")
    ap.add_argument("--freeze-encoder", dest="freeze_encoder", action="store_true", default=None)
    ap.add_argument("--train-encoder", dest="freeze_encoder", action="store_false")
    ap.add_argument("--no-vis", action="store_true")
    ap.add_argument("--train-only", default="",
                    help="train only parameters whose names start with one of these comma-separated prefixes, "
                         "e.g. downstream_head1.dpt,downstream_head2.dpt (a pointmap-only phase that leaves the "
                         "2D outputs unchanged)")
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=5e-5)
    ap.add_argument("--lr-min", type=float, default=1e-6)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--weight-decay", type=float, default=0.05)
    ap.add_argument("--clip", type=float, default=1.0)
    ap.add_argument("--npos", type=int, default=4096)
    ap.add_argument("--dyn-ratio", type=float, default=0.95)
    ap.add_argument("--temperature", type=float, default=0.05)
    ap.add_argument("--w-static", type=float, default=0.075)
    ap.add_argument("--w-dynamic", type=float, default=0.075)
    ap.add_argument("--w-vis", type=float, default=1.0)
    ap.add_argument("--no-match-conf", action="store_true",
                    help="plain InfoNCE (no descriptor-confidence weighting of the matching loss)")
    ap.add_argument("--match-conf-alpha", type=float, default=10.0)
    ap.add_argument("--w-dense", type=float, default=0.0,
                    help="weight of the dense localisation term: softmax over every pixel of view 2 against the "
                         "exact sub-pixel match's bilinear weights (0: off, the paper's losses only)")
    ap.add_argument("--dense-temperature", type=float, default=0.05)
    ap.add_argument("--dense-queries", type=int, default=512, help="positives per pair in the dense term")
    ap.add_argument("--teacher", help="teacher descriptor maps for --data (python -m pointst3r_net teacher): "
                    "enables similarity distillation with --w-distill")
    ap.add_argument("--w-distill", type=float, default=0.0)
    ap.add_argument("--distill-temperature", type=float, default=0.05, help="student softmax temperature")
    ap.add_argument("--distill-teacher-temperature", type=float, default=0.05)
    ap.add_argument("--distill-queries", type=int, default=256, help="random view-1 pixels per pair")
    ap.add_argument("--w-regress", type=float, default=0.0,
                    help="with --teacher: weight of the per-pixel regression of both views' descriptors onto "
                         "the teacher's, 1 - cos(P d, t) (losses.regress_loss)")
    ap.add_argument("--regress-proj", default="linear", choices=["linear", "none"],
                    help="P: a learned linear map descriptor -> teacher channels (kept in last.pth, never "
                         "exported), or none (the channel counts must match)")
    ap.add_argument("--regress-proj-lr-scale", type=float, default=20.0,
                    help="P's learning rate as a multiple of --lr (no weight decay)")
    ap.add_argument("--teacher-share", type=float, default=None,
                    help="with --teacher: draw this share of the pairs from the videos that have teacher maps, "
                         "the rest from the others (alone, without a teacher loss: the control run's pairs)")
    ap.add_argument("--strides", default=DEFAULT_STRIDES)
    ap.add_argument("--stride-weights", default="linear", choices=["linear", "uniform"],
                    help="stride probability: growing linearly with the stride (default) or uniform")
    ap.add_argument("--crop", default="", help="train the first --crop-steps steps on WxH windows at the model's "
                    "scale (e.g. 128x96), the same region of both frames; full-size views after")
    ap.add_argument("--crop-steps", type=int, default=0)
    ap.add_argument("--full-every", type=int, default=0,
                    help="every N-th step of the crop phase is full size (0: none), so the full-size-only "
                         "parts (visibility over the whole frame) keep training")
    ap.add_argument("--shift", type=float, default=0.0,
                    help="crop steps: move view 2's window by up to this many model pixels against view 1's "
                         "(uniform in x and y; sub-patch shifts the network must be equivariant to)")
    ap.add_argument("--scale-jitter", type=float, default=1.0,
                    help="crop steps: scale view 2's window by a factor in [1/F, F] against view 1's")
    ap.add_argument("--same-frame", type=float, default=0.0,
                    help="share of pairs whose view 2 is view 1's frame again (with --shift: pure translations)")
    ap.add_argument("--photos", help="folder of photographs (PNG / JPEG): a share of the pairs is one of them on a "
                    "plane seen by two cameras, with exact correspondences (pointst3r_net/planes.py)")
    ap.add_argument("--photo-share", type=float, default=0.0, help="with --photos: the share of such pairs")
    ap.add_argument("--photo-still", type=float, default=0.0,
                    help="with --photos: the share of photo pairs whose second camera is the first one (zero "
                         "motion, each view its own colour jitter): still points of a still camera")
    ap.add_argument("--photo-teacher", help="with --photos: the teacher's maps of those photographs (python -m "
                    "pointst3r_net teacher --photos), warped into both views of each photo pair for --w-regress")
    ap.add_argument("--pointmap-every", type=int, default=1,
                    help="run the DPT pointmap heads and their regression loss every N-th step (0: never); "
                         "the other steps train matching and visibility only")
    ap.add_argument("--dyn-ratio-start", type=float, default=None,
                    help="dynamic share r for the first --dyn-ratio-steps steps (curriculum), --dyn-ratio after")
    ap.add_argument("--dyn-ratio-steps", type=int, default=0)
    ap.add_argument("--bf16", action="store_true", help="bfloat16 autocast for the forward pass (AMX / AVX512-BF16 CPUs)")
    ap.add_argument("--prefetch", action="store_true", help="build the next batch in a background thread")
    ap.add_argument("--no-aug", action="store_true")
    ap.add_argument("--overfit", action="store_true", help="repeat the first batch (no augmentation): debugging")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is much faster on a loaded machine)")
    ap.add_argument("--device", default="cpu",
                    help="torch device: cpu (default), cuda, cuda:N, or auto (cuda when available). "
                         "Data loading and the correspondence sampling stay on the CPU")
    ap.add_argument("--save-every", type=int, default=500)
    ap.add_argument("--snapshot-every", type=int, default=0,
                    help="also keep the weights every N steps as RUN_DIR/snap_<step>.pth (learning curve)")
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--ema", type=float, default=0.0,
                    help="keep an exponential moving average of the weights with this decay (e.g. 0.999; 0 = off): "
                         "saved in last.pth and as RUN_DIR/ema_<step>.pth beside each snapshot")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--force", action="store_true")
    return ap


def main(argv=None):
    train(build_parser().parse_args(argv))


if __name__ == "__main__":
    main()
