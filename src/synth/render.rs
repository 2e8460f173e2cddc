//! Per-pixel ray casting against the analytic primitives, shading, and the exact occlusion
//! test used for the tracks.

use super::math::{v3, Affine, Sim, V3};
use super::rng::Rng;
use super::scene::{Scene, Shape, FPS};
use super::texture::TEX_SIZE;

/// Rays start this far along their parameter (camera depth, metres): nothing nearer is hit.
pub const NEAR: f64 = 1e-6;

/// Frequency ratio of the detail texture layer.
const DETAIL: f64 = 5.37;

/// Screen tiles used to cull primitives per pixel.
const TILE: usize = 16;

/// Everything time-dependent of one frame.
#[derive(Clone, Debug)]
pub struct FrameState {
    /// World-to-camera.
    pub w2c: Affine,
    /// Object-to-world for the static scene (index 0, identity) and each object 1..=K.
    pub poses: Vec<Sim>,
    /// Per primitive: camera space -> canonical space.
    pub to_canon: Vec<Affine>,
    /// Direction towards the light, camera space.
    pub light: V3,
    /// Per-channel gain (brightness drift times tint).
    pub gain: [f32; 3],
}

/// Computes frame `t` of `scene`.
pub fn frame_state(scene: &Scene, t: usize) -> FrameState {
    let tau = t as f64 / FPS;
    let w2c = scene.camera.w2c(tau);
    let c2w = w2c.inverse();
    let mut poses = vec![Sim::IDENTITY];
    poses.extend(scene.objects.iter().map(|o| o.pose(tau)));
    let inv_poses: Vec<Affine> = poses.iter().map(|p| p.inverse_affine()).collect();
    let to_canon = scene
        .prims
        .iter()
        .map(|p| p.local.inverse().compose(&inv_poses[p.owner]).compose(&c2w))
        .collect();
    let lk = &scene.look;
    let light_w = super::math::M3::rotation(v3(0.0, 1.0, 0.0), lk.light_rate * tau).mul_v(lk.light);
    let light = w2c.m.mul_v(light_w).normalized();
    let drift = 1.0 + lk.drift_amp * ((lk.drift_freq * tau + lk.drift_phase).sin() as f32);
    let g = lk.gain * drift;
    FrameState {
        w2c,
        poses,
        to_canon,
        light,
        gain: [g * lk.tint[0], g * lk.tint[1], g * lk.tint[2]],
    }
}

/// A ray hit: the ray parameter (= camera-space depth, rays have direction z = 1), the
/// primitive, the canonical-space point and normal.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub tau: f64,
    pub prim: usize,
    pub c: V3,
    pub n: V3,
}

/// Nearest intersection with parameter > NEAR of the ray `o + tau d` with canonical `shape`.
#[inline]
fn intersect(shape: Shape, o: V3, d: V3) -> Option<(f64, V3, V3)> {
    match shape {
        Shape::Sphere => {
            let a = d.dot(d);
            let b = o.dot(d);
            let c = o.dot(o) - 1.0;
            let disc = b * b - a * c;
            if disc < 0.0 {
                return None;
            }
            let sq = disc.sqrt();
            let t1 = (-b - sq) / a;
            let t = if t1 > NEAR {
                t1
            } else {
                let t2 = (-b + sq) / a;
                if t2 > NEAR {
                    t2
                } else {
                    return None;
                }
            };
            let p = o + d * t;
            Some((t, p, p))
        }
        Shape::Box => {
            let mut tmin = f64::NEG_INFINITY;
            let mut tmax = f64::INFINITY;
            let (mut amin, mut amax) = (0usize, 0usize);
            for i in 0..3 {
                let (oi, di) = (o.get(i), d.get(i));
                if di.abs() < 1e-300 {
                    if oi.abs() > 1.0 {
                        return None;
                    }
                    continue;
                }
                let inv = 1.0 / di;
                let (mut t0, mut t1) = ((-1.0 - oi) * inv, (1.0 - oi) * inv);
                if t0 > t1 {
                    std::mem::swap(&mut t0, &mut t1);
                }
                if t0 > tmin {
                    tmin = t0;
                    amin = i;
                }
                if t1 < tmax {
                    tmax = t1;
                    amax = i;
                }
            }
            if tmin > tmax {
                return None;
            }
            let (t, axis) = if tmin > NEAR {
                (tmin, amin)
            } else if tmax > NEAR {
                (tmax, amax)
            } else {
                return None;
            };
            let mut p = o + d * t;
            // snap the face coordinate (exactly on the face)
            let s = if p.get(axis) >= 0.0 { 1.0 } else { -1.0 };
            let mut n = V3::default();
            match axis {
                0 => {
                    p.x = s;
                    n.x = s;
                }
                1 => {
                    p.y = s;
                    n.y = s;
                }
                _ => {
                    p.z = s;
                    n.z = s;
                }
            }
            Some((t, p, n))
        }
        Shape::Quad | Shape::Plane => {
            if d.z.abs() < 1e-300 {
                return None;
            }
            let t = -o.z / d.z;
            if t <= NEAR {
                return None;
            }
            let mut p = o + d * t;
            if shape == Shape::Quad && (p.x.abs() > 1.0 || p.y.abs() > 1.0) {
                return None;
            }
            p.z = 0.0;
            Some((t, p, v3(0.0, 0.0, 1.0)))
        }
    }
}

/// The camera-space ray direction (z = 1) through continuous pixel position (x, y).
#[inline]
pub fn ray_dir(k: &[f64; 4], x: f64, y: f64) -> V3 {
    v3((x - k[2]) / k[0], (y - k[3]) / k[1], 1.0)
}

/// Nearest hit among primitives `cands` of the camera ray with direction `d`.
#[inline]
pub fn cast_dir(
    scene: &Scene,
    fs: &FrameState,
    cands: impl Iterator<Item = usize>,
    d: V3,
) -> Option<Hit> {
    let mut best: Option<Hit> = None;
    for i in cands {
        let m = &fs.to_canon[i];
        let (o, dc) = (m.t, m.m.mul_v(d));
        if let Some((t, c, n)) = intersect(scene.prims[i].shape, o, dc) {
            if best.is_none_or(|b| t < b.tau) {
                best = Some(Hit {
                    tau: t,
                    prim: i,
                    c,
                    n,
                });
            }
        }
    }
    best
}

/// Nearest hit of the ray through continuous pixel position (x, y), all primitives.
pub fn cast(scene: &Scene, fs: &FrameState, x: f64, y: f64) -> Option<Hit> {
    cast_dir(scene, fs, 0..scene.prims.len(), ray_dir(&scene.k, x, y))
}

/// The unit camera-space normal at a hit, facing the camera.
pub fn normal_cam(fs: &FrameState, hit: &Hit, d: V3) -> V3 {
    let n = fs.to_canon[hit.prim].m.tmul_v(hit.n).normalized();
    if n.dot(d) > 0.0 {
        -n
    } else {
        n
    }
}

/// Shaded colour of a hit along camera ray `d`; `footprint` scales the pixel's size (0.5 for
/// 2x2 supersampling).
#[inline]
fn shade(scene: &Scene, fs: &FrameState, hit: &Hit, d: V3, footprint: f64) -> [f32; 3] {
    let p = &scene.prims[hit.prim];
    let n = normal_cam(fs, hit, d);
    let dn = d.normalized();
    let cos = n.dot(dn).abs().max(0.15);
    let c = hit.c;
    let nt = TEX_SIZE as f64;
    let (u, v, tpm) = match p.shape {
        Shape::Quad | Shape::Plane => (c.x * p.ext.x * p.tpm, c.y * p.ext.y * p.tpm, p.tpm),
        Shape::Box => {
            let a = if hit.n.x != 0.0 {
                0
            } else if hit.n.y != 0.0 {
                1
            } else {
                2
            };
            let (b, e) = ((a + 1) % 3, (a + 2) % 3);
            let face = (2 * a + usize::from(hit.n.get(a) > 0.0)) as f64 * 97.0;
            (
                c.get(b) * p.ext.get(b) * p.tpm + face,
                c.get(e) * p.ext.get(e) * p.tpm + face,
                p.tpm,
            )
        }
        Shape::Sphere => {
            let ang = c.z.atan2(c.x) + std::f64::consts::PI;
            let r = (p.ext.x + p.ext.y + p.ext.z) / 3.0;
            (
                ang / std::f64::consts::TAU * 2.0 * nt * p.wraps,
                c.y.clamp(-1.0, 1.0).acos() / std::f64::consts::PI * nt * p.wraps,
                nt * p.wraps / (std::f64::consts::PI * r),
            )
        }
    };
    let scale = fs.poses[p.owner].s;
    let tpp = tpm / scale * hit.tau / scene.k[0] / cos * footprint;
    let tex = &scene.textures[p.texture];
    let (u, v) = (u + p.uv_offset.0, v + p.uv_offset.1);
    let mut alb = tex.sample(u, v, tpp);
    // Detail: the same texture at DETAIL x the frequency modulates the luminance, so surfaces
    // seen up close (magnified textures) keep fine structure; mip-filtered to nothing far away.
    let tpd = tpp * DETAIL;
    if tpd < (TEX_SIZE as f64) {
        let d = tex.sample(u * DETAIL + 71.3, v * DETAIL + 29.7, tpd);
        let m = tex.mean_luma();
        let r = ((d[0] + d[1] + d[2]) / (3.0 * m) - 1.0).clamp(-1.0, 1.0) * 0.35 + 1.0;
        alb = [alb[0] * r, alb[1] * r, alb[2] * r];
    }
    let lk = &scene.look;
    let l = lk.ambient + lk.diffuse * (n.dot(fs.light).max(0.0) as f32);
    [alb[0] * l, alb[1] * l, alb[2] * l]
}

/// One rendered frame.
pub struct FrameBuffers {
    /// RGB8, row-major.
    pub rgb: Vec<u8>,
    /// Camera-space depth through each pixel centre, `inf` where nothing is hit.
    pub depth: Vec<f32>,
    /// Owner of the surface at each pixel centre (0 static, k object), 255 for nothing.
    pub ids: Vec<u8>,
}

/// Per tile, the primitives whose bounding sphere's projection overlaps it.
fn cull(scene: &Scene, fs: &FrameState) -> (usize, Vec<Vec<u16>>) {
    let (w, h) = (scene.width, scene.height);
    let (tw, th) = (w.div_ceil(TILE), h.div_ceil(TILE));
    let mut tiles = vec![Vec::new(); tw * th];
    let k = &scene.k;
    for (i, p) in scene.prims.iter().enumerate() {
        let inv = fs.to_canon[i].inverse();
        let col = |j: usize| inv.m.col(j).norm();
        let r = match p.shape {
            Shape::Sphere => col(0).max(col(1)).max(col(2)),
            Shape::Box => (col(0).powi(2) + col(1).powi(2) + col(2).powi(2)).sqrt(),
            Shape::Quad => (col(0).powi(2) + col(1).powi(2)).sqrt(),
            Shape::Plane => f64::INFINITY,
        } * 1.001
            + 1e-9;
        let c = inv.t;
        let rect = if r.is_finite() && c.z - r > 1e-3 {
            let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            for corner in 0..8 {
                let q = c + v3(
                    if corner & 1 == 0 { -r } else { r },
                    if corner & 2 == 0 { -r } else { r },
                    if corner & 4 == 0 { -r } else { r },
                );
                let (x, y) = (k[0] * q.x / q.z + k[2], k[1] * q.y / q.z + k[3]);
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
            if x1 < -1.0 || y1 < -1.0 || x0 > w as f64 + 1.0 || y0 > h as f64 + 1.0 {
                continue;
            }
            let tx = |x: f64| ((x / TILE as f64).floor().max(0.0) as usize).min(tw - 1);
            let ty = |y: f64| ((y / TILE as f64).floor().max(0.0) as usize).min(th - 1);
            (tx(x0 - 1.0), tx(x1 + 1.0), ty(y0 - 1.0), ty(y1 + 1.0))
        } else if c.z + r < 0.0 {
            continue; // entirely behind the camera
        } else {
            (0, tw - 1, 0, th - 1)
        };
        for ty in rect.2..=rect.3 {
            for tx in rect.0..=rect.1 {
                tiles[ty * tw + tx].push(i as u16);
            }
        }
    }
    (tw, tiles)
}

/// Renders frame `t` (state `fs`) with `ss x ss` supersampling for colour; `seed` drives the
/// sensor noise.
pub fn render_frame(
    scene: &Scene,
    fs: &FrameState,
    t: usize,
    ss: usize,
    seed: u64,
) -> FrameBuffers {
    let (w, h) = (scene.width, scene.height);
    let (tw, tiles) = cull(scene, fs);
    let mut rgb = vec![0u8; w * h * 3];
    let mut depth = vec![f32::INFINITY; w * h];
    let mut ids = vec![255u8; w * h];
    let mut rng = Rng::derive(seed, &[0x4015E, t as u64]);
    let noise = scene.look.noise;
    let ss = ss.max(1);
    let footprint = 1.0 / ss as f64;
    let inv_n = 1.0 / (ss * ss) as f32;
    let k = &scene.k;
    for y in 0..h {
        for x in 0..w {
            let cands = &tiles[(y / TILE) * tw + x / TILE];
            let it = || cands.iter().map(|&i| i as usize);
            let dc = ray_dir(k, x as f64 + 0.5, y as f64 + 0.5);
            let centre = cast_dir(scene, fs, it(), dc);
            let i = y * w + x;
            let mut col = [0.0f32; 3];
            if let Some(hc) = centre {
                depth[i] = hc.tau as f32;
                ids[i] = scene.prims[hc.prim].owner as u8;
            }
            if let Some(hc) = centre {
                col = shade(scene, fs, &hc, dc, 1.0);
            }
            if ss > 1 {
                // Adaptive supersampling: where all sub-rays see the centre's primitive, the
                // mip-mapped centre sample already is the pixel's filtered colour; elsewhere
                // (silhouettes, creases) the sub-samples are shaded and averaged.
                let mut subs = [None; 16];
                let mut uniform = true;
                for sy in 0..ss {
                    for sx in 0..ss {
                        let d = ray_dir(
                            k,
                            x as f64 + (sx as f64 + 0.5) / ss as f64,
                            y as f64 + (sy as f64 + 0.5) / ss as f64,
                        );
                        let hs = cast_dir(scene, fs, it(), d);
                        let same = match (&hs, &centre) {
                            (Some(a), Some(b)) => {
                                a.prim == b.prim
                                    && (scene.prims[a.prim].shape != Shape::Box || a.n == b.n)
                            }
                            (None, None) => true,
                            _ => false,
                        };
                        uniform &= same;
                        subs[sy * ss + sx] = hs.map(|h| (h, d));
                    }
                }
                if !uniform {
                    col = [0.0; 3];
                    for (h, d) in subs[..ss * ss].iter().flatten() {
                        let c = shade(scene, fs, h, *d, footprint);
                        for ch in 0..3 {
                            col[ch] += c[ch] * inv_n;
                        }
                    }
                }
            }
            for ch in 0..3 {
                let v = col[ch] * fs.gain[ch] + noise * rng.normal() as f32;
                rgb[i * 3 + ch] = (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
            }
        }
    }
    FrameBuffers { rgb, depth, ids }
}
