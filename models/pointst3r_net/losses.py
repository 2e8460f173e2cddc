"""PointSt3R training losses.

total = ConfLoss(Regr3D(L21, avg-distance normalisation), alpha=0.2)
      + w_static  * ConfMatching(InfoNCE 'proper', T=0.05) over static correspondences
      + w_dynamic * ConfMatching(InfoNCE, T=0.05) over dynamic correspondences
      + w_vis     * balanced BCE on the visibility logits
with w_static = w_dynamic = 0.075, w_vis = 1.0 (paper, Eq. final_loss).

Beyond the paper, off by default: + w_dense * the dense sub-pixel localisation cross-entropy
(softmax over every pixel of view 2), + w_distill * the similarity distillation KL from a
pretrained teacher's descriptors (issue 23; models/README.md, "Localisation and distillation")
and + w_regress * the per-pixel regression of the descriptors onto the teacher's
(`regress_loss`: 1 - cos(P d, t), P a learned linear map; "Regression onto DISK").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from .data import PHOTO_META_PREFIX


@dataclass
class LossConfig:
    conf_alpha: float = 0.2
    temperature: float = 0.05
    w_static: float = 0.075
    w_dynamic: float = 0.075
    w_vis: float = 1.0
    # MASt3R's ConfMatchingLoss: loss * c - alpha * log c with c = mean of the two desc confs
    match_conf: bool = True
    match_conf_alpha: float = 10.0
    npos: int = 4096  # positives per pair (padded with negatives when fewer)
    dyn_ratio: float = 0.95  # r: share of the positives budget given to dynamic correspondences
    # dense localisation term (not in the paper): for up to `dense_queries` of the sampled
    # positives, cross-entropy of the softmax over *every* pixel of view 2 against the bilinear
    # weights of the exact sub-pixel match on its four nearest pixel centres. Every neighbour of
    # the true pixel is a negative, so the loss cares about the last pixel.
    w_dense: float = 0.0
    dense_temperature: float = 0.05
    dense_queries: int = 512
    # teacher similarity distillation (not in the paper): KL(teacher || student) of the softmax
    # over view 2's pixels for `distill_queries` random pixels of view 1
    w_distill: float = 0.0
    distill_temperature: float = 0.05
    distill_teacher_temperature: float = 0.05
    distill_queries: int = 256
    # per-pixel regression onto the teacher (not in the paper): mean over both views' pixels of
    # 1 - cos(P d, t) for pairs whose video has teacher maps
    w_regress: float = 0.0


def _avg_dist_norm(p1, p2, v1, v2):
    """Per-sample normalisation by the mean distance of valid points (both views) to the origin."""
    d = (p1.norm(dim=-1) * v1).flatten(1).sum(1) + (p2.norm(dim=-1) * v2).flatten(1).sum(1)
    n = v1.flatten(1).sum(1) + v2.flatten(1).sum(1)
    f = (d / n.clamp(min=1)).clamp(min=1e-8)
    return p1 / f[:, None, None, None], p2 / f[:, None, None, None]


def conf_regression_loss(pred, gt, alpha: float):
    """pred: pts3d1, pts3d2 [B,H,W,3], conf1, conf2 [B,H,W]; gt: pts1, pts2, valid1, valid2."""
    v1, v2 = gt["valid1"].float(), gt["valid2"].float()
    pp1, pp2 = _avg_dist_norm(pred["pts3d1"], pred["pts3d2"], v1, v2)
    gp1, gp2 = _avg_dist_norm(gt["pts1"], gt["pts2"], v1, v2)
    total = pred["pts3d1"].new_zeros(())
    parts = {}
    for k, (pp, gp, m, c) in enumerate(((pp1, gp1, gt["valid1"], pred["conf1"]), (pp2, gp2, gt["valid2"], pred["conf2"])), 1):
        if m.any():
            l = (pp[m] - gp[m]).norm(dim=-1)  # L21: Euclidean distance per pixel
            conf = c[m]
            cl = (l * conf - alpha * torch.log(conf)).mean()
            parts[f"regr{k}"] = float(l.mean())
            total = total + cl
    return total, parts


def sample_matches(m1, m2, mdyn, npos: int, dyn_ratio: float, rng: np.random.Generator):
    """Pick up to dyn_ratio*npos dynamic and (1-dyn_ratio)*npos static correspondences."""
    dyn_idx = np.nonzero(mdyn)[0]
    sta_idx = np.nonzero(~mdyn)[0]
    n_dyn = min(len(dyn_idx), int(round(dyn_ratio * npos)))
    n_sta = min(len(sta_idx), int(round((1 - dyn_ratio) * npos)))
    pick = np.concatenate([rng.choice(dyn_idx, n_dyn, replace=False) if n_dyn else np.zeros(0, np.int64),
                           rng.choice(sta_idx, n_sta, replace=False) if n_sta else np.zeros(0, np.int64)])
    return m1[pick], m2[pick], mdyn[pick], pick


def bilinear_targets(xy: np.ndarray, W: int, H: int):
    """Exact match positions [P,2] (raster convention) -> the four nearest pixel centres' flat
    indices [P,4] and bilinear weights [P,4] (weights of centres outside the frame moved to the
    nearest inside one by clamping, so each row sums to 1)."""
    x = xy[:, 0].astype(np.float64) - 0.5
    y = xy[:, 1].astype(np.float64) - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    idx, wts = [], []
    for dy, wy in ((0, 1 - fy), (1, fy)):
        for dx, wx in ((0, 1 - fx), (1, fx)):
            xi = np.clip(x0 + dx, 0, W - 1).astype(np.int64)
            yi = np.clip(y0 + dy, 0, H - 1).astype(np.int64)
            idx.append(yi * W + xi)
            wts.append(wx * wy)
    return np.stack(idx, 1), np.stack(wts, 1).astype(np.float32)


def dense_localisation_loss(d1, d2, i1, tidx, tw, temperature):
    """d1, d2: [HW, D] unit descriptors; i1: [P] query pixels of view 1; tidx, tw: [P,4]
    target pixels of view 2 and their weights. -> [P] cross-entropy over all of view 2."""
    logp = torch.log_softmax(d1[i1] @ d2.T / temperature, dim=1)  # [P, HW]
    return -(logp.gather(1, tidx) * tw).sum(1)


def distill_loss(d1, d2, t1, t2, q, ts, tt):
    """Similarity distillation: KL(p_teacher || p_student) over view 2's pixels for query
    pixels q of view 1. d*: [HW, D] student unit descriptors, t*: [HW, C] teacher unit
    descriptors at the same pixels. -> [P]."""
    with torch.no_grad():
        pt = torch.softmax(t1[q] @ t2.T / tt, dim=1)
    logps = torch.log_softmax(d1[q] @ d2.T / ts, dim=1)
    return (pt * (torch.log(pt.clamp(min=1e-12)) - logps)).sum(1)


def regress_loss(d, t, proj=None):
    """Per-pixel regression of student descriptors onto teacher descriptors: mean of
    1 - cos(P d, t). d: [N, D] student descriptors, t: [N, C] teacher (unit length), proj: a
    module D -> C (None: D must equal C, the descriptors are compared as they are). 0 when the
    projected descriptor points where the teacher's does, 2 when opposite."""
    x = proj(d) if proj is not None else d
    if x.shape[-1] != t.shape[-1]:
        raise ValueError(f"regress_loss: student gives {x.shape[-1]} channels, teacher {t.shape[-1]}")
    return (1 - F.cosine_similarity(x, t, dim=-1, eps=1e-6)).mean()


def infonce_pair(d1, d2, c1, c2, i1, i2, neg1, neg2, temperature, match_conf, conf_alpha):
    """One pair. d1, d2: [HW, D] unit descriptors; c1, c2: [HW] desc confidences;
    i1, i2: [P] matched flat indices; neg1, neg2: extra negative indices.
    Proper InfoNCE: -log softmax over view-2 candidates - log softmax over view-1 candidates."""
    a = d1[torch.cat([i1, neg1])]
    b = d2[torch.cat([i2, neg2])]
    P = i1.shape[0]
    sim = a @ b.T / temperature  # [P+n1, P+n2]
    diag = torch.arange(P, device=sim.device)
    pos = sim[diag, diag]
    loss = -(pos - torch.logsumexp(sim[:P], dim=1)) - (pos - torch.logsumexp(sim[:, :P], dim=0))
    if match_conf:
        conf = 0.5 * (c1[i1] + c2[i2])
        loss = loss * conf - conf_alpha * torch.log(conf)
    return loss


def matching_loss(pred, batch, cfg: LossConfig, rng: np.random.Generator, proj=None):
    B = pred["desc1"].shape[0]
    D = pred["desc1"].shape[-1]
    d1 = pred["desc1"].reshape(B, -1, D)
    d2 = pred["desc2"].reshape(B, -1, D)
    c1 = pred["desc_conf1"].reshape(B, -1)
    c2 = pred["desc_conf2"].reshape(B, -1)
    HW = d1.shape[1]
    H, W = pred["desc1"].shape[1:3]
    stat, dyn, dense_s, dense_d, dist, regr = [], [], [], [], [], []
    for b in range(B):
        if cfg.w_regress > 0 and "teach1" in batch and batch["teach1"][b] is not None:
            t12 = torch.cat([batch["teach1"][b].reshape(HW, -1), batch["teach2"][b].reshape(HW, -1)])
            regr.append(regress_loss(torch.cat([d1[b], d2[b]]), t12, proj).reshape(1))
        if cfg.w_distill > 0 and "teach1" in batch and batch["teach1"][b] is not None:
            t1 = batch["teach1"][b].reshape(HW, -1)
            t2 = batch["teach2"][b].reshape(HW, -1)
            q = torch.as_tensor(rng.choice(HW, min(cfg.distill_queries, HW), replace=False), device=d1.device)
            dist.append(distill_loss(d1[b], d2[b], t1, t2, q, cfg.distill_temperature, cfg.distill_teacher_temperature))
        # a photograph on a plane (planes.py) has only static matches: its whole budget goes to them
        photo = str(batch["meta"][b][0]).startswith(PHOTO_META_PREFIX) if "meta" in batch else False
        m1, m2, md, pick = sample_matches(batch["m1"][b], batch["m2"][b], batch["mdyn"][b], cfg.npos,
                                          0.0 if photo else cfg.dyn_ratio, rng)
        if len(m1) == 0:
            continue
        if cfg.w_dense > 0:
            sub = np.arange(len(m1)) if len(m1) <= cfg.dense_queries else rng.choice(len(m1), cfg.dense_queries,
                                                                                     replace=False)
            tidx, tw = bilinear_targets(batch["m2xy"][b][pick[sub]], W, H)
            ld_ = dense_localisation_loss(d1[b], d2[b], torch.as_tensor(m1[sub], device=d1.device),
                                          torch.as_tensor(tidx, device=d1.device),
                                          torch.as_tensor(tw, device=d1.device), cfg.dense_temperature)
            mds = torch.as_tensor(md[sub], device=d1.device)
            dense_s.append(ld_[~mds])
            dense_d.append(ld_[mds])
        npad = max(0, cfg.npos - len(m1))
        # pad with negatives: random pixels not among the sampled ones
        n1 = rng.choice(np.setdiff1d(np.arange(HW), m1), min(npad, HW - len(np.unique(m1))), replace=False)
        n2 = rng.choice(np.setdiff1d(np.arange(HW), m2), min(npad, HW - len(np.unique(m2))), replace=False)
        t = lambda x: torch.as_tensor(np.asarray(x, dtype=np.int64), device=d1.device)
        l = infonce_pair(d1[b], d2[b], c1[b], c2[b], t(m1), t(m2), t(n1), t(n2), cfg.temperature,
                         cfg.match_conf, cfg.match_conf_alpha)
        mdt = torch.as_tensor(md, device=d1.device)
        stat.append(l[~mdt])
        dyn.append(l[mdt])
    zero = d1.new_zeros(())

    def mean(parts):
        x = torch.cat(parts) if parts else d1.new_zeros(0)
        return x.mean() if x.numel() else zero

    extra = {"dense_static": mean(dense_s), "dense_dynamic": mean(dense_d), "distill": mean(dist),
             "regress": mean(regr), "n_regress": len(regr)}
    ls = torch.cat(stat) if stat else d1.new_zeros(0)
    ld = torch.cat(dyn) if dyn else d1.new_zeros(0)
    return (ls.mean() if ls.numel() else zero), (ld.mean() if ld.numel() else zero), int(ls.numel()), \
        int(ld.numel()), extra


def balanced_bce(logits, target, valid):
    """Positives and negatives weighted 1/2 each (per view), over valid pixels."""
    x = logits[valid]
    y = target[valid].float()
    if x.numel() == 0:
        return logits.new_zeros(())
    l = F.binary_cross_entropy_with_logits(x, y, reduction="none")
    npos, nneg = y.sum(), (1 - y).sum()
    loss = logits.new_zeros(())
    if npos > 0:
        loss = loss + 0.5 * (l * y).sum() / npos
    if nneg > 0:
        loss = loss + 0.5 * (l * (1 - y)).sum() / nneg
    if npos == 0 or nneg == 0:
        loss = loss * 2
    return loss


def total_loss(pred, batch, cfg: LossConfig, rng: np.random.Generator, proj=None):
    """`proj`: the regression term's learned map (`regress_loss`). Steps that skip the DPT heads
    (no `pts3d1` in pred: matching-only steps) have no pointmap regression term; their log
    reports it as NaN so curves do not mix the two kinds of step."""
    if "pts3d1" in pred:
        regr, parts = conf_regression_loss(pred, batch, cfg.conf_alpha)
        regr_log = float(regr)
    else:
        regr, parts, regr_log = pred["desc1"].new_zeros(()), {}, float("nan")
    ls, ld, ns, nd, extra = matching_loss(pred, batch, cfg, rng, proj)
    vis = pred["desc1"].new_zeros(())
    if "vis1" in pred:
        vis = balanced_bce(pred["vis1"], batch["vis1"], batch["valid1"]) + balanced_bce(pred["vis2"], batch["vis2"], batch["valid2"])
    total = regr + cfg.w_static * ls + cfg.w_dynamic * ld + cfg.w_vis * vis
    # the dense term weighs static and dynamic queries by the same w_dense (their shares follow r)
    dense = extra["dense_static"] + extra["dense_dynamic"]
    if cfg.w_dense > 0:
        total = total + cfg.w_dense * dense
    if cfg.w_distill > 0:
        total = total + cfg.w_distill * extra["distill"]
    if cfg.w_regress > 0:
        total = total + cfg.w_regress * extra["regress"]
    logs = {"total": float(total), "conf_regr": regr_log, "match_static": float(ls), "match_dynamic": float(ld),
            "vis": float(vis), "n_static": ns, "n_dynamic": nd, **parts}
    if cfg.w_dense > 0:
        logs.update(dense_static=float(extra["dense_static"]), dense_dynamic=float(extra["dense_dynamic"]))
    if cfg.w_distill > 0:
        logs["distill"] = float(extra["distill"])
    if cfg.w_regress > 0:
        # NaN on a step without teacher pairs (not a zero that would pull the curve down)
        logs["regress"] = float(extra["regress"]) if extra["n_regress"] else float("nan")
    return total, logs
