"""Training pairs from real photographs: a photo on a plane, seen by two cameras (`train --photos`).

Issue 23's lever "real photographs carry it best": a photo is pasted on the world plane Z = 0
(2 world units wide, centred on the origin, texture y down like the image) and two pinhole
cameras at the model's scale look at it. Each view is rendered exactly (per pixel centre: ray,
intersection with the plane, bilinear sample of the photo pre-filtered to the view's texel
density), with its depth (the intersection's camera z) and an all-static object map, so the
pair goes through the same `data.pair_targets` as a synthetic video frame pair: exact
sub-pixel correspondences (the homography the two poses induce), pointmaps, visibility
(in frame and on the photo), every match static. Camera 2 is camera 1 moved by a random rigid
motion: half of the pairs small (a few pixels: the sub-patch shifts the patch-16 network must
learn to follow), half large (an orbit of up to 15 degrees of tilt and 25 of roll around the
view's look-at point, a fifth of the distance in depth, a quarter of the view across).

    pairs = PhotoPlanes("data/textures"); tg = pairs.load_pair(rng, 256, 192, crop=(128, 96))
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from .data import (CORRESPONDENCE_ABSOLUTE, CORRESPONDENCE_RELATIVE, PHOTO_META_PREFIX, DataError, View, color_jitter,
                   pair_targets)

PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg")
# the smallest photo side that still covers a 256-pixel view at the closest zoom without
# magnifying it by more than 2x
MIN_SIDE = 128
WORLD_WIDTH = 2.0


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """World-to-camera rotation from angles in radians (camera x right, y down, z forward)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return rz @ rx @ ry


class PhotoPlanes:
    """The photographs of a folder (PNG / JPEG, RGB), each drawn with equal probability. With
    `teacher` (a folder `python -m pointst3r_net teacher --photos` wrote) each pair also carries
    the teacher's map of the photo warped into both views (`teach1`, `teach2`: [h, w, C] unit
    vectors, zero off the photo), for `train --w-regress`. A `still` share of the pairs keeps
    camera 2 exactly at camera 1 (`train --photo-still`): the same view twice, told apart only by
    each view's own colour jitter, so that matching learns to hold still points still on
    photographs too (every match is the identity, to the pixel centre)."""

    def __init__(self, root, rel: float = CORRESPONDENCE_RELATIVE, abs_: float = CORRESPONDENCE_ABSOLUTE,
                 teacher=None, still: float = 0.0):
        if not 0.0 <= still <= 1.0:
            raise DataError(f"still share {still}: must be in [0, 1] (--photo-still)")
        self.still = float(still)
        self.root = Path(root)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: not a folder of photographs (--photos)")
        self.paths = sorted(p for p in self.root.iterdir() if p.suffix.lower() in PHOTO_SUFFIXES)
        if not self.paths:
            raise DataError(f"{self.root}: no .png / .jpg photographs in it (--photos)")
        self.rel, self.abs = rel, abs_
        self._cache: dict = {}
        self.teacher = Path(teacher) if teacher else None
        self.channels = None
        self._maps: dict = {}
        if self.teacher is not None:
            from .teacher import PHOTO_TEACH_FORMAT

            mp = self.teacher / "photo_teach.json"
            if not mp.is_file():
                raise DataError(f"{mp}: missing (not a photo teacher folder: run `python -m pointst3r_net teacher "
                                f"--photos {self.root}`)")
            try:
                meta = json.loads(mp.read_text())
            except ValueError as e:
                raise DataError(f"{mp}: not JSON ({e})") from e
            if meta.get("format") != PHOTO_TEACH_FORMAT:
                raise DataError(f"{mp}: field 'format' is {meta.get('format')!r}, expected {PHOTO_TEACH_FORMAT!r}")
            missing = [p.name for p in self.paths if p.name not in set(meta.get("photos", []))]
            if missing:
                raise DataError(f"{mp}: field 'photos' lacks {missing[0]} (and {len(missing) - 1} more) of "
                                f"{self.root}: written for another folder")
            self.channels = int(meta["channels"])

    def teacher_map(self, k: int) -> np.ndarray:
        if k not in self._maps:
            p = self.teacher / (self.paths[k].name + ".npy")
            try:
                m = np.load(p, mmap_mode="r")
            except (OSError, ValueError) as e:
                raise DataError(f"{p}: unreadable teacher map ({e})") from e
            if m.ndim != 3 or m.shape[-1] != self.channels:
                raise DataError(f"{p}: shape {m.shape}, expected [h, w, {self.channels}]")
            self._maps[k] = m
        return self._maps[k]

    def photo(self, k: int) -> np.ndarray:
        if k not in self._cache:
            p = self.paths[k]
            try:
                img = np.asarray(Image.open(p).convert("RGB"))
            except (OSError, ValueError) as e:
                raise DataError(f"{p}: not a readable image ({e})") from e
            if min(img.shape[:2]) < MIN_SIDE:
                raise DataError(f"{p}: {img.shape[1]}x{img.shape[0]} is smaller than {MIN_SIDE} pixels on a side")
            self._cache[k] = img
        return self._cache[k]

    def load_pair(self, rng, out_w: int, out_h: int, crop=None, augment: bool = True, k=None) -> dict:
        """A pair in `data.load_pair`'s layout: out_w x out_h views, or with crop=(cw, ch) a
        cw x ch window at the full view's scale (the cameras' focal length is that of the full
        out_w-wide view)."""
        k = int(rng.integers(len(self.paths))) if k is None else k
        img = self.photo(k)
        Hp, Wp = img.shape[:2]
        world_h = WORLD_WIDTH * Hp / Wp
        vw, vh = (crop if crop is not None else (out_w, out_h))
        hfov = np.deg2rad(rng.uniform(45.0, 70.0))
        f = out_w / (2.0 * np.tan(hfov / 2.0))
        K = np.array([f, f, vw / 2.0, vh / 2.0])
        # camera 1: the full view would show 35-75 % of the photo's width (or its height)
        span = min(WORLD_WIDTH, world_h * out_w / out_h) * rng.uniform(0.35, 0.75)
        d = span * f / out_w
        R1 = rotation(*np.deg2rad(rng.uniform(-12, 12, 2)), np.deg2rad(rng.uniform(-10, 10)))
        # the point the view centre looks at: the full view stays on the photo (but for the tilt)
        ax = 0.45 * max(0.0, WORLD_WIDTH - span)
        ay = 0.45 * max(0.0, world_h - span * out_h / out_w)
        look = np.array([rng.uniform(-ax, ax), rng.uniform(-ay, ay), 0.0])
        C1 = look - d * (R1.T @ np.array([0.0, 0.0, 1.0]))
        # (the still draw only when a share is set: older commands draw the same pairs as before)
        if self.still > 0.0 and rng.random() < self.still:
            R2, C2 = R1.copy(), C1.copy()
        elif rng.random() < 0.5:
            # small: the camera moved by up to ~6 model pixels, turned by ~1 degree, 3 % zoom
            px = d / f
            dC = np.array([rng.uniform(-6, 6) * px, rng.uniform(-6, 6) * px, rng.uniform(-0.03, 0.03) * d])
            R2 = rotation(*np.deg2rad(rng.uniform(-1, 1, 3))) @ R1
            C2 = C1 + R1.T @ dC
        else:
            # large: the camera orbits the photo (up to 15 degrees of tilt, 25 of roll, 20 % in
            # distance) around a look-at point moved by up to a quarter of the rendered view
            vspan = span * vw / out_w
            look2 = look + R1.T @ np.array([rng.uniform(-0.25, 0.25) * vspan, rng.uniform(-0.25, 0.25) * vspan * vh / vw,
                                            0.0])
            R2 = rotation(*np.deg2rad(rng.uniform(-15, 15, 2)), np.deg2rad(rng.uniform(-25, 25))) @ R1
            C2 = look2 - d * rng.uniform(0.8, 1.2) * (R2.T @ np.array([0.0, 0.0, 1.0]))
        # texture density: photo pixels per world unit at full resolution, against the view's
        # pixels per world unit at distance d; the photo pre-filtered once to ~1.25x the views'
        tex_scale = min(1.0, 1.25 * (f / d) / (Wp / WORLD_WIDTH))
        if tex_scale < 1.0:
            sw, sh = max(2, int(round(Wp * tex_scale))), max(2, int(round(Hp * tex_scale)))
            tex = np.asarray(Image.fromarray(img).resize((sw, sh), Image.Resampling.LANCZOS))
        else:
            tex = img
        rendered = [self._render(tex, world_h, K, R, C, vw, vh) for R, C in ((R1, C1), (R2, C2))]
        views = [v for v, _ in rendered]
        if augment:
            for v in views:
                v.rgb = color_jitter(rng, v.rgb)
        tg = pair_targets(views[0], views[1], self.rel, self.abs)
        tg["img1"] = views[0].rgb
        tg["img2"] = views[1].rgb
        tg["meta"] = (PHOTO_META_PREFIX + self.paths[k].name, 0, 1)
        if self.teacher is not None:
            tmap = self.teacher_map(k)
            for key, (_, (u, v, ok)) in zip(("teach1", "teach2"), rendered):
                tg[key] = _sample_map(tmap, u, v, ok)
        return tg

    def _render(self, tex, world_h, K, R, C, vw, vh) -> tuple:
        """`tex`: the photo, pre-filtered. -> (View, (u, v, ok)): the view and each pixel's
        photo coordinates in [0, 1]."""
        fx, fy, cx, cy = K
        u, v = np.meshgrid(np.arange(vw) + 0.5, np.arange(vh) + 0.5)
        rays = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1) @ R  # world directions (R^T r)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -C[2] / rays[..., 2]  # camera z of the hit (the camera ray has z = 1)
        X = C + t[..., None] * rays
        th, tw = tex.shape[:2]
        # the photo's own coordinates in [0, 1] (of its width and height)
        pu = (X[..., 0] + WORLD_WIDTH / 2) / WORLD_WIDTH
        pv = (X[..., 1] + world_h / 2) / world_h
        mx = (pu * tw - 0.5).astype(np.float32)
        my = (pv * th - 0.5).astype(np.float32)
        ok = np.isfinite(t) & (t > 0) & (mx >= 0) & (mx <= tw - 1) & (my >= 0) & (my <= th - 1)
        mx = np.where(ok, mx, -10).astype(np.float32)
        my = np.where(ok, my, -10).astype(np.float32)
        rgb = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        depth = np.where(ok, t, np.inf).astype(np.float32)
        w2c = np.eye(4)
        w2c[:3, :3] = R
        w2c[:3, 3] = -R @ C
        view = View(np.ascontiguousarray(rgb), depth, np.zeros((vh, vw), np.uint8), K.astype(np.float64), w2c,
                    np.eye(4)[None])
        return view, (pu, pv, ok)


def _sample_map(tmap: np.ndarray, u: np.ndarray, v: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """A teacher map [h, w, C] of a photo sampled bilinearly at the photo coordinates (u, v) in
    [0, 1] (cell centres at (i + 0.5) / w), unit length; zero where `ok` is false."""
    h, w, C = tmap.shape
    xs = np.clip(np.nan_to_num(u) * w - 0.5, 0, w - 1)
    ys = np.clip(np.nan_to_num(v) * h - 0.5, 0, h - 1)
    xa = np.minimum(np.floor(xs).astype(np.int64), max(w - 2, 0))
    ya = np.minimum(np.floor(ys).astype(np.int64), max(h - 2, 0))
    xb, yb = np.minimum(xa + 1, w - 1), np.minimum(ya + 1, h - 1)
    fx = (xs - xa).astype(np.float32)[..., None]
    fy = (ys - ya).astype(np.float32)[..., None]
    m = tmap
    top = np.asarray(m[ya, xa], np.float32) * (1 - fx) + np.asarray(m[ya, xb], np.float32) * fx
    bot = np.asarray(m[yb, xa], np.float32) * (1 - fx) + np.asarray(m[yb, xb], np.float32) * fx
    out = top * (1 - fy) + bot * fy
    out /= np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-6)
    out[~ok] = 0.0
    return out
