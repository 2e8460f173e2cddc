"""A tiny pointst3r-synth v1 dataset rendered with numpy (docs/formats.md layout).

Scene: a textured static background plane (world z = 6, only below y = -1.2: above is "sky",
nothing hit), one textured square object (object-local plane z = 0, half-size 0.7) moving and
rotating in front of it, a camera translating along x.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image

REL, ABS = 1e-4, 1e-4


def _tex(x, y, seed):
    r = np.random.default_rng(seed)
    f = r.uniform(2, 7, size=(3, 2))
    ph = r.uniform(0, 6.28, size=(3,))
    ch = [0.5 + 0.25 * np.sin(f[c, 0] * x + ph[c]) + 0.25 * np.sin(f[c, 1] * y + 2 * ph[c]) for c in range(3)]
    return np.stack(ch, -1)


def object_pose(t):
    a = 0.12 * t
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = [-0.6 + 0.12 * t, 0.15 * np.sin(0.5 * t), 3.5]
    return P


def render(W, H, t):
    fx = fy = 0.9 * W
    cx, cy = W / 2, H / 2
    C = np.array([0.04 * t, 0.0, 0.0])
    w2c = np.eye(4)
    w2c[:3, 3] = -C
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1)
    depth = np.full((H, W), np.inf)
    obj = np.full((H, W), 255, np.uint8)
    rgb = np.zeros((H, W, 3))
    # background plane z = 6 (world); camera has no rotation so z_cam = s
    s = (6.0 - C[2]) / d[..., 2]
    X = C + s[..., None] * d
    hit = X[..., 1] > -1.2
    depth[hit] = s[hit]
    obj[hit] = 0
    rgb[hit] = _tex(X[..., 0], X[..., 1], 1)[hit]
    # object square
    P = object_pose(t)
    Pi = np.linalg.inv(P)
    o = Pi[:3, :3] @ C + Pi[:3, 3]
    dd = d @ Pi[:3, :3].T
    s2 = -o[2] / dd[..., 2]
    L = o + s2[..., None] * dd
    hit2 = (s2 > 0) & (np.abs(L[..., 0]) < 0.7) & (np.abs(L[..., 1]) < 0.7) & (s2 < depth)
    depth[hit2] = s2[hit2]
    obj[hit2] = 1
    rgb[hit2] = _tex(3 * L[..., 0], 3 * L[..., 1], 2)[hit2]
    K = np.array([fx, fy, cx, cy])
    return (rgb * 255).clip(0, 255).astype(np.uint8), depth, obj, K, w2c, P


def write_dataset(root, n_videos=2, T=12, W=64, H=48, seed=0, first=0):
    root = Path(root)
    names = [f"synth_{i:04d}" for i in range(n_videos)]
    rng = np.random.default_rng(seed)
    for vi, name in enumerate(names):
        vdir = root / name / "frames"
        vdir.mkdir(parents=True, exist_ok=True)
        depths, objs, Ks, w2cs, poses = [], [], [], [], []
        t_off = (vi + first) * 0.5
        for t in range(T):
            rgb, depth, obj, K, w2c, P = render(W, H, t + t_off)
            Image.fromarray(rgb).save(vdir / f"{t:05d}.png")
            depths.append(depth)
            objs.append(obj)
            Ks.append(K)
            w2cs.append(w2c)
            poses.append(np.stack([np.eye(4), P]))
        # a few tracks on the background (static) and the object (dynamic), frame 0 surface points
        N = 8
        pix = rng.integers([0, 0], [W, H], size=(N, 2))
        tracks3d = np.zeros((N, T, 3))
        dyn = np.zeros(N, bool)
        tobj = np.zeros(N, np.int32)
        for n, (x, y) in enumerate(pix):
            z = depths[0][y, x]
            z = z if np.isfinite(z) else 6.0
            k = int(objs[0][y, x]) if objs[0][y, x] != 255 else 0
            Xc = z * np.array([(x + 0.5 - Ks[0][2]) / Ks[0][0], (y + 0.5 - Ks[0][3]) / Ks[0][1], 1.0])
            Xw = np.linalg.inv(w2cs[0]) @ np.append(Xc, 1)
            Xo = np.linalg.inv(poses[0][k]) @ Xw
            for t in range(T):
                tracks3d[n, t] = (poses[t][k] @ Xo)[:3]
            dyn[n] = k != 0
            tobj[n] = k
        tr2d = np.zeros((N, T, 2))
        occ = np.zeros((N, T), bool)
        oof = np.zeros((N, T), bool)
        for t in range(T):
            Xc = (w2cs[t] @ np.concatenate([tracks3d[:, t], np.ones((N, 1))], 1).T).T[:, :3]
            fx, fy, cx, cy = Ks[t]
            u = fx * Xc[:, 0] / Xc[:, 2] + cx
            v = fy * Xc[:, 1] / Xc[:, 2] + cy
            tr2d[:, t] = np.stack([u, v], 1)
            oof[:, t] = (Xc[:, 2] <= 0) | (u < 0) | (u >= W) | (v < 0) | (v >= H)
            for n in range(N):
                if oof[n, t]:
                    occ[n, t] = True
                    continue
                dz = depths[t][int(v[n]), int(u[n])]
                occ[n, t] = not (dz >= Xc[n, 2] * (1 - REL) - ABS)
        np.savez(
            root / name / "annotations.npz",
            tracks_2d=tr2d.astype(np.float32), tracks_3d=tracks3d.astype(np.float32), occluded=occ,
            out_of_frame=oof, dynamic=dyn, track_object=tobj, query_frame=np.zeros(N, np.int32),
            intrinsics=np.array(Ks, np.float32), extrinsics_w2c=np.array(w2cs, np.float32),
            depth=np.array(depths).astype(np.float16), object_id=np.array(objs, np.uint8),
            object_poses=np.array(poses, np.float32),
        )
    meta = {"format": "pointst3r-synth", "version": 1, "videos": names, "width": W, "height": H, "frames": T,
            "tracks": 8, "seed": seed, "preset": None, "occlusion_tolerance": {"relative": REL, "absolute": ABS},
            "generator": "tests/synth_fixture.py"}
    (root / "dataset.json").write_text(json.dumps(meta))
    return root
