"""Reader for the `pointst3r-synth` v1 dataset (docs/formats.md) and the training pairs.

Dense supervision between frames i and j follows docs/formats.md exactly: for pixel p of
frame i with finite depth z and object k: X_cam = z K_i^-1 (p_x+0.5, p_y+0.5, 1),
X_world = inv(w2c_i) X_cam, X_obj = inv(pose_i[k]) X_world, X'_world = pose_j[k] X_obj,
X'_cam = w2c_j X'_world, projected with K_j; visible in j iff it lands in the frame and
|depth[j, q] - z'| <= relative z' + absolute at its nearest pixel centre q, with relative /
absolute from `correspondence_tolerance` (not the tracks' exact `occlusion_tolerance`).

A training view is a crop of a frame resized to the model's input size: the crop changes the
intrinsics (raster convention) and depth / object ids are resampled by nearest pixel centre.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image


class DataError(ValueError):
    pass


# generator defaults (src/synth/mod.rs CORRESPONDENCE_RELATIVE / _ABSOLUTE, docs/formats.md)
CORRESPONDENCE_RELATIVE = 0.03
CORRESPONDENCE_ABSOLUTE = 0.01

# the first field of a photograph pair's `meta` (planes.py; losses.py gives such pairs all their
# positives as static matches)
PHOTO_META_PREFIX = "photo:"

REQUIRED_KEYS = ("intrinsics", "extrinsics_w2c", "depth", "object_id", "object_poses")


PACK_FORMAT = "pointst3r-synth-packed"


class SynthDataset:
    """A pointst3r-synth dataset. With `packed` (a folder written by `pack_dataset`) frames,
    depth and object ids are read from uncompressed, memory-mapped .npy files instead of
    decoding two PNGs and a whole video's compressed annotations for every training pair
    (measured: 45 % of a 128x96 training step before packing)."""

    def __init__(self, root, packed=None):
        self.root = Path(root)
        self.packed = Path(packed) if packed else None
        meta_path = self.root / "dataset.json"
        if not meta_path.is_file():
            raise DataError(f"{meta_path}: missing (not a pointst3r-synth dataset)")
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != "pointst3r-synth":
            raise DataError(f"{meta_path}: field 'format' is {meta.get('format')!r}, expected 'pointst3r-synth'")
        if meta.get("version") != 1:
            raise DataError(f"{meta_path}: field 'version' is {meta.get('version')!r}, expected 1")
        self.meta = meta
        self.videos = list(meta["videos"])
        if not self.videos:
            raise DataError(f"{meta_path}: field 'videos' is empty")
        # Dense correspondences use the z-buffer test with `correspondence_tolerance` (formats.md),
        # NOT the exact-surface `occlusion_tolerance` (1e-4) of the tracks: depth is float16
        # (relative precision 2^-11) and the nearest pixel centre is up to half a pixel from the
        # projection, so 1e-4 marks most truly visible correspondences occluded (measured on the
        # train preset: 3-65 %, median ~4 %, of valid pixels visible instead of 50-99 %).
        # Datasets written before the key existed get the generator's constants (0.03, 0.01 m).
        tol = meta.get("correspondence_tolerance", {})
        self.rel = float(tol.get("relative", CORRESPONDENCE_RELATIVE))
        self.abs = float(tol.get("absolute", CORRESPONDENCE_ABSOLUTE))
        occ = meta.get("occlusion_tolerance", {})
        self.occ_rel = float(occ.get("relative", 1e-4))
        self.occ_abs = float(occ.get("absolute", 1e-4))
        self.width, self.height, self.frames = int(meta["width"]), int(meta["height"]), int(meta["frames"])
        self._cache: dict = {}
        if self.packed is not None:
            pm = self.packed / "pack.json"
            if not pm.is_file():
                raise DataError(f"{pm}: missing (not a packed dataset: run `python -m pointst3r_net pack`)")
            info = json.loads(pm.read_text())
            if info.get("format") != PACK_FORMAT:
                raise DataError(f"{pm}: field 'format' is {info.get('format')!r}, expected {PACK_FORMAT!r}")
            if info.get("dataset") != meta:
                raise DataError(f"{pm}: field 'dataset' differs from {meta_path}: packed from another dataset")

    def _packed_annotations(self, vid: str) -> dict:
        d = self.packed / vid
        try:
            z = np.load(d / "small.npz")
            a = {k: z[k] for k in ("intrinsics", "extrinsics_w2c", "object_poses")}
            a["depth"] = np.load(d / "depth.npy", mmap_mode="r")
            a["object_id"] = np.load(d / "object_id.npy", mmap_mode="r")
            a["frames"] = np.load(d / "frames.npy", mmap_mode="r")
        except (OSError, KeyError, ValueError) as e:
            raise DataError(f"{d}: unreadable packed video ({e})") from e
        return a

    def annotations(self, vid: str) -> dict:
        if self.packed is not None:
            if vid not in self._cache:
                self._cache[vid] = self._packed_annotations(vid)
            return self._cache[vid]
        if vid not in self._cache:
            p = self.root / vid / "annotations.npz"
            if not p.is_file():
                raise DataError(f"{p}: missing")
            z = np.load(p)
            for k in REQUIRED_KEYS:
                if k not in z.files:
                    raise DataError(f"{p}: key '{k}' missing")
            a = {k: z[k] for k in REQUIRED_KEYS}
            a["depth"] = a["depth"].astype(np.float32)
            T = a["depth"].shape[0]
            if a["intrinsics"].shape != (T, 4) or a["extrinsics_w2c"].shape != (T, 4, 4):
                raise DataError(f"{p}: intrinsics/extrinsics_w2c shapes {a['intrinsics'].shape}/{a['extrinsics_w2c'].shape} do not match {T} frames")
            if len(self._cache) > 8:
                self._cache.pop(next(iter(self._cache)))
            self._cache[vid] = a
        return self._cache[vid]

    def frame(self, vid: str, t: int) -> np.ndarray:
        if self.packed is not None:
            f = self.annotations(vid)["frames"]
            if not 0 <= t < f.shape[0]:
                raise DataError(f"{self.packed / vid}: frame {t} out of range ({f.shape[0]} frames)")
            return np.asarray(f[t])
        p = self.root / vid / "frames" / f"{t:05d}.png"
        if not p.is_file():
            raise DataError(f"{p}: missing")
        return np.asarray(Image.open(p).convert("RGB"))

    def num_frames(self, vid: str) -> int:
        return int(self.annotations(vid)["depth"].shape[0])


@dataclass
class View:
    rgb: np.ndarray  # [H,W,3] uint8 at model size
    depth: np.ndarray  # [H,W] float32 (inf = nothing hit)
    obj: np.ndarray  # [H,W] uint8
    K: np.ndarray  # fx, fy, cx, cy (raster convention, model pixels)
    w2c: np.ndarray  # [4,4]
    poses: np.ndarray  # [K+1,4,4] object-to-world at this frame


def make_view(rgb, depth, obj, K, w2c, poses, box, out_w, out_h) -> View:
    """Crop box (x0, y0, x1, y1) in source pixels (floats ok), resized to out_w x out_h."""
    x0, y0, x1, y1 = box
    sx, sy = out_w / (x1 - x0), out_h / (y1 - y0)
    img = Image.fromarray(rgb).resize((out_w, out_h), Image.Resampling.BILINEAR, box=(x0, y0, x1, y1))
    # nearest source pixel for each model pixel centre
    H, W = depth.shape
    cols = np.clip(np.floor(x0 + (np.arange(out_w) + 0.5) / sx).astype(int), 0, W - 1)
    rows = np.clip(np.floor(y0 + (np.arange(out_h) + 0.5) / sy).astype(int), 0, H - 1)
    fx, fy, cx, cy = [float(v) for v in K]
    K2 = np.array([fx * sx, fy * sy, (cx - x0) * sx, (cy - y0) * sy], np.float64)
    return View(np.array(img), depth[np.ix_(rows, cols)].astype(np.float32), obj[np.ix_(rows, cols)],
                K2, w2c.astype(np.float64), poses.astype(np.float64))


def unproject(view: View):
    """-> X_cam [H,W,3] float64 (nan where no depth), valid [H,W]."""
    H, W = view.depth.shape
    fx, fy, cx, cy = view.K
    u = np.arange(W) + 0.5
    v = np.arange(H) + 0.5
    uu, vv = np.meshgrid(u, v)
    z = view.depth.astype(np.float64)
    valid = np.isfinite(z) & (z > 0)
    z = np.where(valid, z, np.nan)
    X = np.stack([(uu - cx) / fx * z, (vv - cy) / fy * z, z], axis=-1)
    return X, valid


def _h(X):
    return np.concatenate([X, np.ones(X.shape[:-1] + (1,))], axis=-1)


def _apply(T, X):
    return (_h(X) @ T.T)[..., :3]


def correspondences(vi: View, vj: View, rel: float, abs_: float) -> dict:
    """Dense i -> j supervision at model resolution.

    -> valid [H,W] (pixel of i has depth), q [H,W,2] int (x, y) nearest pixel in j,
       inframe [H,W], visible [H,W], dynamic [H,W] (world position changes between i and j),
       Xi_cam [H,W,3] (camera i coordinates)."""
    Xc, valid = unproject(vi)
    H, W = vi.depth.shape
    k = vi.obj.astype(np.int64)
    kk = np.where(valid & (k != 255), k, 0)
    Xw = _apply(np.linalg.inv(vi.w2c), Xc)
    inv_pi = np.linalg.inv(vi.poses)  # [K+1,4,4]
    M = vj.poses[kk] @ inv_pi[kk]  # [H,W,4,4]: X'_world = pose_j[k] inv(pose_i[k]) X_world
    Xw2 = np.einsum("hwab,hwb->hwa", M, _h(Xw))[..., :3]
    Xc2 = _apply(vj.w2c, Xw2)
    fx, fy, cx, cy = vj.K
    z2 = Xc2[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        u = fx * Xc2[..., 0] / z2 + cx
        v = fy * Xc2[..., 1] / z2 + cy
    Hj, Wj = vj.depth.shape
    inframe = valid & (z2 > 0) & (u >= 0) & (u < Wj) & (v >= 0) & (v < Hj)
    qx = np.clip(np.floor(np.nan_to_num(u, nan=-1.0)), 0, Wj - 1).astype(np.int64)
    qy = np.clip(np.floor(np.nan_to_num(v, nan=-1.0)), 0, Hj - 1).astype(np.int64)
    dj = vj.depth[qy, qx].astype(np.float64)
    with np.errstate(invalid="ignore"):
        visible = inframe & np.isfinite(dj) & (np.abs(dj - z2) <= rel * z2 + abs_)
    scale = np.nanmean(np.linalg.norm(Xc, axis=-1)) if valid.any() else 1.0
    with np.errstate(invalid="ignore"):
        dynamic = valid & (np.linalg.norm(Xw2 - Xw, axis=-1) > 1e-4 * scale)
    uv = np.stack([np.nan_to_num(u, nan=-1.0), np.nan_to_num(v, nan=-1.0)], -1)
    return {"valid": valid, "q": np.stack([qx, qy], -1), "uv": uv, "inframe": inframe, "visible": visible,
            "dynamic": dynamic, "Xi_cam": Xc}


def pair_targets(vi: View, vj: View, rel: float, abs_: float) -> dict:
    """Everything the losses need for the pair (view 1 = i, view 2 = j)."""
    c12 = correspondences(vi, vj, rel, abs_)
    c21 = correspondences(vj, vi, rel, abs_)
    # view 2's points in camera i: X_cam_j -> world (at time j) -> camera i
    T_ji = vi.w2c @ np.linalg.inv(vj.w2c)
    pts2 = _apply(T_ji, c21["Xi_cam"])
    H, W = vi.depth.shape
    idx1 = np.nonzero(c12["visible"].reshape(-1))[0]
    q = c12["q"].reshape(-1, 2)[idx1]
    return {
        "pts1": np.nan_to_num(c12["Xi_cam"]).astype(np.float32),
        "valid1": c12["valid"],
        "pts2": np.nan_to_num(pts2).astype(np.float32),
        "valid2": c21["valid"],
        "vis1": c12["visible"],  # pixel of view 1 visible in view 2
        "vis2": c21["visible"],
        # matches: flat index in view 1, flat index in view 2, dynamic flag
        "m1": idx1.astype(np.int64),
        "m2": (q[:, 1] * W + q[:, 0]).astype(np.int64),
        "mdyn": c12["dynamic"].reshape(-1)[idx1],
        # the exact (sub-pixel) position of each match in view 2, raster convention (pixel
        # (x, y) covers [x, x+1) x [y, y+1)): m2 is the pixel that contains it
        "m2xy": c12["uv"].reshape(-1, 2)[idx1].astype(np.float32),
    }


def feasible_strides(strides, T: int) -> list:
    s = [int(x) for x in strides if 0 < int(x) <= T - 1]
    if len(s) >= 3:
        return s
    # short video: spread 9 strides over 1..T-1 (same linear-growing preference)
    return sorted(set(int(round(x)) for x in np.linspace(1, T - 1, 9)))


def sample_pair(rng: np.random.Generator, T: int, strides, weights: str = "linear") -> tuple[int, int]:
    """Temporal stride with probability growing linearly with the stride (`linear`) or the same
    for every stride (`uniform`)."""
    s = np.array(feasible_strides(strides, T), dtype=np.float64)
    if weights == "linear":
        p = s / s.sum()
    elif weights == "uniform":
        p = np.full(len(s), 1.0 / len(s))
    else:
        raise ValueError(f"stride weights must be 'linear' or 'uniform', got {weights!r}")
    stride = int(rng.choice(s, p=p))
    i = int(rng.integers(0, T - stride))
    j = i + stride
    if rng.random() < 0.5:
        i, j = j, i
    return i, j


def random_box(rng, W, H, out_w, out_h, augment: bool):
    """Crop with the model's aspect ratio, 70-100 % of the largest such crop, random position."""
    aspect = out_w / out_h
    bw, bh = (W, W / aspect) if W / H < aspect else (H * aspect, H)
    if augment:
        s = rng.uniform(0.7, 1.0)
        bw, bh = bw * s, bh * s
        x0 = rng.uniform(0, W - bw)
        y0 = rng.uniform(0, H - bh)
    else:
        x0, y0 = (W - bw) / 2, (H - bh) / 2
    return (x0, y0, x0 + bw, y0 + bh)


def color_jitter(rng, rgb: np.ndarray) -> np.ndarray:
    x = rgb.astype(np.float32)
    b = rng.uniform(0.7, 1.3)
    c = rng.uniform(0.7, 1.3)
    s = rng.uniform(0.7, 1.3)
    x = x * b
    m = x.mean()
    x = (x - m) * c + m
    g = x.mean(axis=-1, keepdims=True)
    x = (x - g) * s + g
    return np.clip(x, 0, 255).astype(np.uint8)


def crop_window(rng, box, out_w, out_h, crop_w, crop_h):
    """A crop_w x crop_h window (model pixels) at the model's scale inside `box`, the region of
    the frame a full-size view would show (resized to out_w x out_h): -> source-pixel box."""
    x0, y0, x1, y1 = box
    sx, sy = (x1 - x0) / out_w, (y1 - y0) / out_h
    cw, ch = crop_w * sx, crop_h * sy
    cx0 = x0 + rng.uniform(0, (x1 - x0) - cw)
    cy0 = y0 + rng.uniform(0, (y1 - y0) - ch)
    return (cx0, cy0, cx0 + cw, cy0 + ch)


def jitter_box(rng, box, W, H, out_w, out_h, shift: float, scale_jitter: float):
    """`box` (source pixels, shown at out_w x out_h model pixels) moved by up to `shift` model
    pixels in x and y (uniform, continuous) and scaled about its centre by a factor in
    [1/scale_jitter, scale_jitter] (log-uniform), then moved back inside the W x H frame (a box
    larger than the frame is shrunk to fit, keeping its aspect)."""
    x0, y0, x1, y1 = box
    bw, bh = x1 - x0, y1 - y0
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    if shift > 0:
        cx += rng.uniform(-shift, shift) * bw / out_w
        cy += rng.uniform(-shift, shift) * bh / out_h
    if scale_jitter > 1:
        f = float(np.exp(rng.uniform(-np.log(scale_jitter), np.log(scale_jitter))))
        bw, bh = bw * f, bh * f
    g = min(1.0, W / bw, H / bh)
    bw, bh = bw * g, bh * g
    cx = min(max(cx, bw / 2), W - bw / 2)
    cy = min(max(cy, bh / 2), H - bh / 2)
    return (cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2)


def load_pair(ds: SynthDataset, rng, out_w, out_h, strides, augment=True, vid=None, ij=None, crop=None,
              stride_weights="linear", teacher=None, shift: float = 0.0, scale_jitter: float = 1.0,
              same_frame: float = 0.0) -> dict:
    """One training pair at out_w x out_h, or with crop=(cw, ch) a cw x ch window at the same
    scale, over the same region of both frames (the token grid shrinks; RoPE is relative).
    With `shift` / `scale_jitter` (crops only) view 2's window is moved by up to `shift` model
    pixels and scaled by up to `scale_jitter` against view 1's (`jitter_box`): without them a
    still camera makes the identity the right answer for most pixels, and a patch-16 network
    never sees the sub-patch shifts it must be equivariant to. With probability `same_frame`
    view 2 is view 1's frame again (with a shift: a pure translation and scaling of one image,
    the cleanest lesson in equivariance)."""
    vid = vid if vid is not None else ds.videos[int(rng.integers(len(ds.videos)))]
    a = ds.annotations(vid)
    T = a["depth"].shape[0]
    i, j = ij if ij is not None else sample_pair(rng, T, strides, stride_weights)
    if same_frame > 0 and ij is None and rng.random() < same_frame:
        j = i
    views, boxes = [], []
    shared = None
    for t in (i, j):
        rgb = ds.frame(vid, t)
        H, W = rgb.shape[:2]
        if a["depth"].shape[1:] != (H, W):
            raise DataError(f"{ds.root / vid}: frame {t} is {W}x{H} but depth is {a['depth'].shape[2]}x{a['depth'].shape[1]}")
        if crop is not None:
            if shared is None:
                shared = crop_window(rng, random_box(rng, W, H, out_w, out_h, augment), out_w, out_h, *crop)
                box = shared
            else:
                box = shared
                if shift > 0 or scale_jitter > 1:
                    box = jitter_box(rng, shared, W, H, crop[0], crop[1], shift, scale_jitter)
            v = make_view(rgb, a["depth"][t], a["object_id"][t], a["intrinsics"][t], a["extrinsics_w2c"][t],
                          a["object_poses"][t], box, crop[0], crop[1])
            if augment:
                v.rgb = color_jitter(rng, v.rgb)
            views.append(v)
            boxes.append(box)
            continue
        box = random_box(rng, W, H, out_w, out_h, augment)
        v = make_view(rgb, a["depth"][t], a["object_id"][t], a["intrinsics"][t], a["extrinsics_w2c"][t],
                      a["object_poses"][t], box, out_w, out_h)
        if augment:
            v.rgb = color_jitter(rng, v.rgb)
        views.append(v)
        boxes.append(box)
    tg = pair_targets(views[0], views[1], ds.rel, ds.abs)
    if teacher is not None and teacher.has(vid):
        from .teacher import sample_teacher

        vh, vw = views[0].depth.shape
        maps = teacher.video(vid)
        for key, t, box in (("teach1", i, boxes[0]), ("teach2", j, boxes[1])):
            tg[key] = sample_teacher(maps[t], teacher.stride, box, vw, vh)
    tg["img1"] = views[0].rgb
    tg["img2"] = views[1].rgb
    tg["meta"] = (vid, i, j)
    return tg


def pack_dataset(root, out, progress=True) -> int:
    """Writes `out`: per video frames.npy uint8 [T,H,W,3], depth.npy float16 [T,H,W],
    object_id.npy uint8 [T,H,W] (uncompressed, for mmap) and small.npz (intrinsics,
    extrinsics, poses), plus pack.json recording the source dataset.json. Videos already packed
    are kept (a re-run resumes); each video is written to a temporary folder and renamed.
    -> number of videos packed by this call."""
    import os
    import shutil

    ds = SynthDataset(root)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pm = out / "pack.json"
    if pm.exists():
        info = json.loads(pm.read_text())
        if info.get("dataset") != ds.meta:
            raise DataError(f"{pm}: packed from another dataset than {ds.root}; use another --out")
    tmp = pm.with_suffix(".tmp")
    tmp.write_text(json.dumps({"format": PACK_FORMAT, "version": 1, "source": str(ds.root), "dataset": ds.meta}))
    os.replace(tmp, pm)
    n = 0
    for k, vid in enumerate(ds.videos):
        dst = out / vid
        if (dst / "small.npz").is_file():
            continue
        a = ds.annotations(vid)
        T = a["depth"].shape[0]
        frames = np.stack([ds.frame(vid, t) for t in range(T)])
        z = np.load(ds.root / vid / "annotations.npz")
        work = out / f".{vid}.tmp"
        shutil.rmtree(work, ignore_errors=True)
        work.mkdir()
        np.save(work / "frames.npy", frames)
        np.save(work / "depth.npy", z["depth"].astype(np.float16))
        np.save(work / "object_id.npy", z["object_id"].astype(np.uint8))
        np.savez(work / "small.npz", intrinsics=a["intrinsics"], extrinsics_w2c=a["extrinsics_w2c"],
                 object_poses=a["object_poses"])
        shutil.rmtree(dst, ignore_errors=True)
        os.replace(work, dst)
        n += 1
        if progress and (k + 1) % 50 == 0:
            print(f"packed {k + 1}/{len(ds.videos)} videos", flush=True)
    return n


def pack_main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(prog="python -m pointst3r_net pack",
                                 description="uncompressed, memory-mappable copy of a synth dataset for training")
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    n = pack_dataset(a.data, a.out)
    print(f"packed {n} videos into {a.out}")
