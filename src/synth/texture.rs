//! Textures: procedural (multi-octave value and gradient noise, stripes, checkers, blobs,
//! gradients, mixtures) and crops of photographs, stored as mip pyramids and sampled
//! trilinearly with mirrored repetition (seamless tiling for any image).

use std::path::{Path, PathBuf};

use super::rng::Rng;
use crate::error::{Error, Result};

/// Side of every texture's base level, in texels.
pub const TEX_SIZE: usize = 256;

/// One level of a mip pyramid: RGB display values in [0, 1].
#[derive(Clone, Debug)]
struct Level {
    size: usize,
    data: Vec<[f32; 3]>,
}

/// A square texture with its mip pyramid.
#[derive(Clone, Debug)]
pub struct Texture {
    levels: Vec<Level>,
    mean_luma: f32,
}

#[inline]
fn mirror(i: i64, n: i64) -> usize {
    let p = 2 * n;
    let m = i.rem_euclid(p);
    (if m >= n { p - 1 - m } else { m }) as usize
}

impl Texture {
    /// Builds the pyramid from a `size x size` base image (size a power of two).
    pub fn new(size: usize, data: Vec<[f32; 3]>) -> Texture {
        debug_assert_eq!(data.len(), size * size);
        let mut levels = vec![Level { size, data }];
        while levels.last().unwrap().size > 1 {
            let prev = levels.last().unwrap();
            let n = prev.size / 2;
            let mut d = vec![[0.0f32; 3]; n * n];
            for y in 0..n {
                for x in 0..n {
                    let mut acc = [0.0f32; 3];
                    for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                        let p = prev.data[(2 * y + dy) * prev.size + 2 * x + dx];
                        for c in 0..3 {
                            acc[c] += 0.25 * p[c];
                        }
                    }
                    d[y * n + x] = acc;
                }
            }
            levels.push(Level { size: n, data: d });
        }
        let m = levels.last().unwrap().data[0];
        let mean_luma = ((m[0] + m[1] + m[2]) / 3.0).max(0.02);
        Texture { levels, mean_luma }
    }

    /// Mean of (r + g + b) / 3 over the texture (at least 0.02).
    pub fn mean_luma(&self) -> f32 {
        self.mean_luma
    }

    /// Bilinear lookup at level `l`, `(u, v)` in base-level texels.
    #[inline]
    fn bilinear(&self, l: usize, u: f64, v: f64) -> [f32; 3] {
        let lv = &self.levels[l];
        let inv = 1.0 / (1u64 << l) as f64;
        let x = u * inv - 0.5;
        let y = v * inv - 0.5;
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = ((x - x0) as f32, (y - y0) as f32);
        let n = lv.size as i64;
        let (xi, yi) = (x0 as i64, y0 as i64);
        let (xa, xb) = (mirror(xi, n), mirror(xi + 1, n));
        let (ya, yb) = (mirror(yi, n) * lv.size, mirror(yi + 1, n) * lv.size);
        let (p00, p01, p10, p11) = (
            lv.data[ya + xa],
            lv.data[ya + xb],
            lv.data[yb + xa],
            lv.data[yb + xb],
        );
        let mut out = [0.0f32; 3];
        for c in 0..3 {
            let top = p00[c] + (p01[c] - p00[c]) * fx;
            let bot = p10[c] + (p11[c] - p10[c]) * fx;
            out[c] = top + (bot - top) * fy;
        }
        out
    }

    /// Trilinear lookup: `(u, v)` in base-level texels, `texels_per_pixel` the footprint of a
    /// pixel on the texture (selects the mip level).
    #[inline]
    pub fn sample(&self, u: f64, v: f64, texels_per_pixel: f64) -> [f32; 3] {
        let lod = if texels_per_pixel > 1.0 {
            texels_per_pixel.log2()
        } else {
            0.0
        };
        let max = (self.levels.len() - 1) as f64;
        let lod = lod.min(max);
        let l0 = lod.floor() as usize;
        let f = (lod - l0 as f64) as f32;
        let a = self.bilinear(l0, u, v);
        if f < 1e-3 || l0 + 1 >= self.levels.len() {
            return a;
        }
        let b = self.bilinear(l0 + 1, u, v);
        [
            a[0] + (b[0] - a[0]) * f,
            a[1] + (b[1] - a[1]) * f,
            a[2] + (b[2] - a[2]) * f,
        ]
    }
}

// ---------------------------------------------------------------------------------------------
// Procedural noise.

#[inline]
fn lattice(seed: u64, x: i64, y: i64) -> u64 {
    // one multiply-xorshift round over a linear combination: cheap and well mixed enough for
    // noise lattices
    let mut z = seed
        ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    z = (z ^ (z >> 31)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z ^ (z >> 29)
}

/// 16 unit gradient directions for gradient noise.
const GRADS: [(f64, f64); 16] = {
    let mut g = [(0.0, 0.0); 16];
    // cos/sin of k * 22.5 degrees, written out (const fn has no trigonometry)
    let c = [
        1.0,
        0.923_879_532_511_286_7,
        std::f64::consts::FRAC_1_SQRT_2,
        0.382_683_432_365_089_8,
        0.0,
        -0.382_683_432_365_089_8,
        -std::f64::consts::FRAC_1_SQRT_2,
        -0.923_879_532_511_286_7,
    ];
    let mut k = 0;
    while k < 16 {
        let (ci, si) = (k % 16, (k + 12) % 16); // sin(a) = cos(a - 90 deg)
        let cv = if ci < 8 { c[ci] } else { -c[ci - 8] };
        let sv = if si < 8 { c[si] } else { -c[si - 8] };
        g[k] = (cv, sv);
        k += 1;
    }
    g
};

#[inline]
fn smooth(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Value noise in [0, 1].
fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (smooth(x - x0), smooth(y - y0));
    let (xi, yi) = (x0 as i64, y0 as i64);
    let v = |a, b| (lattice(seed, a, b) >> 40) as f64 * (1.0 / (1u64 << 24) as f64);
    let top = v(xi, yi) + (v(xi + 1, yi) - v(xi, yi)) * fx;
    let bot = v(xi, yi + 1) + (v(xi + 1, yi + 1) - v(xi, yi + 1)) * fx;
    top + (bot - top) * fy
}

/// Gradient (Perlin-style) noise, roughly in [0, 1].
fn gradient_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (x0, y0) = (x.floor(), y.floor());
    let (xi, yi) = (x0 as i64, y0 as i64);
    let (dx, dy) = (x - x0, y - y0);
    let g = |a: i64, b: i64, px: f64, py: f64| {
        let (gx, gy) = GRADS[(lattice(seed, a, b) >> 60) as usize];
        gx * px + gy * py
    };
    let (fx, fy) = (smooth(dx), smooth(dy));
    let n00 = g(xi, yi, dx, dy);
    let n10 = g(xi + 1, yi, dx - 1.0, dy);
    let n01 = g(xi, yi + 1, dx, dy - 1.0);
    let n11 = g(xi + 1, yi + 1, dx - 1.0, dy - 1.0);
    let top = n00 + (n10 - n00) * fx;
    let bot = n01 + (n11 - n01) * fx;
    (0.5 + 0.75 * (top + (bot - top) * fy)).clamp(0.0, 1.0)
}

/// Multi-octave noise in [0, 1]; `period` is the coarsest feature size in texels.
fn fbm(seed: u64, gradient: bool, x: f64, y: f64, period: f64, octaves: u32, gain: f64) -> f64 {
    let mut sum = 0.0;
    let mut amp = 1.0;
    let mut norm = 0.0;
    let mut f = 1.0 / period;
    for o in 0..octaves {
        let s = seed.wrapping_add((o as u64).wrapping_mul(0x632B_E59B_D9B4_E019));
        let n = if gradient {
            gradient_noise(s, x * f, y * f)
        } else {
            value_noise(s, x * f, y * f)
        };
        sum += amp * n;
        norm += amp;
        amp *= gain;
        f *= 2.0;
    }
    sum / norm
}

fn hsv(h: f64, s: f64, v: f64) -> [f32; 3] {
    let h = h.rem_euclid(1.0) * 6.0;
    let i = h.floor();
    let f = h - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    let (r, g, b) = match i as i32 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    };
    [r as f32, g as f32, b as f32]
}

fn random_color(rng: &mut Rng) -> [f32; 3] {
    hsv(rng.f64(), rng.range(0.1, 0.95), rng.range(0.15, 1.0))
}

/// A piecewise-linear colour ramp.
struct Palette(Vec<[f32; 3]>);

impl Palette {
    fn random(rng: &mut Rng) -> Palette {
        let n = rng.int(2, 4);
        let base = rng.f64();
        let spread = rng.range(0.05, 0.6);
        Palette(
            (0..n)
                .map(|_| {
                    if rng.chance(0.7) {
                        hsv(
                            base + rng.range(-spread, spread),
                            rng.range(0.1, 0.95),
                            rng.range(0.1, 1.0),
                        )
                    } else {
                        random_color(rng)
                    }
                })
                .collect(),
        )
    }
    fn at(&self, s: f64) -> [f32; 3] {
        let s = s.clamp(0.0, 1.0) * (self.0.len() - 1) as f64;
        let i = (s.floor() as usize).min(self.0.len() - 2);
        let f = (s - i as f64) as f32;
        let (a, b) = (self.0[i], self.0[i + 1]);
        [
            a[0] + (b[0] - a[0]) * f,
            a[1] + (b[1] - a[1]) * f,
            a[2] + (b[2] - a[2]) * f,
        ]
    }
}

/// Stretches a [0, 1] noise value's contrast around 0.5.
fn contrast(s: f64, c: f64) -> f64 {
    (0.5 + (s - 0.5) * c).clamp(0.0, 1.0)
}

/// The kinds of procedural texture.
#[derive(Clone, Copy, Debug)]
enum Kind {
    Noise,
    Stripes,
    Checkers,
    Blobs,
    Gradient,
}

fn gen_kind(kind: Kind, rng: &mut Rng, n: usize) -> Vec<[f32; 3]> {
    let seed = rng.next_u64();
    let pal = Palette::random(rng);
    let grad = rng.chance(0.5);
    let mut out = vec![[0.0f32; 3]; n * n];
    match kind {
        Kind::Noise => {
            let period = rng.range(16.0, 96.0);
            let oct = rng.int(4, 7) as u32;
            let gain = rng.range(0.45, 0.7);
            let c = rng.range(1.5, 3.0);
            for y in 0..n {
                for x in 0..n {
                    let s = fbm(seed, grad, x as f64, y as f64, period, oct, gain);
                    out[y * n + x] = pal.at(contrast(s, c));
                }
            }
        }
        Kind::Stripes => {
            let th = rng.range(0.0, std::f64::consts::PI);
            let (c, s) = (th.cos(), th.sin());
            let lambda = rng.range(6.0, 40.0);
            let warp = rng.range(0.0, 3.0);
            let sharp = rng.range(1.0, 8.0);
            for y in 0..n {
                for x in 0..n {
                    let (xf, yf) = (x as f64, y as f64);
                    let w = fbm(seed, grad, xf, yf, 64.0, 3, 0.5) - 0.5;
                    let ph = (xf * c + yf * s) / lambda * std::f64::consts::TAU + warp * 6.0 * w;
                    let v = (sharp * ph.sin()).tanh() * 0.5 + 0.5;
                    out[y * n + x] = pal.at(v);
                }
            }
        }
        Kind::Checkers => {
            let th = rng.range(0.0, std::f64::consts::PI);
            let (c, s) = (th.cos(), th.sin());
            let cell = rng.range(8.0, 48.0);
            let colours: Vec<[f32; 3]> = (0..rng.int(2, 5)).map(|_| random_color(rng)).collect();
            let random_cells = rng.chance(0.5);
            for y in 0..n {
                for x in 0..n {
                    let (xf, yf) = (x as f64, y as f64);
                    let (a, b) = (
                        ((xf * c + yf * s) / cell).floor() as i64,
                        ((-xf * s + yf * c) / cell).floor() as i64,
                    );
                    let i = if random_cells {
                        (lattice(seed, a, b) % colours.len() as u64) as usize
                    } else {
                        ((a + b).rem_euclid(2) as usize) % colours.len()
                    };
                    out[y * n + x] = colours[i];
                }
            }
        }
        Kind::Blobs => {
            let period = rng.range(24.0, 96.0);
            for y in 0..n {
                for x in 0..n {
                    let s = fbm(seed, grad, x as f64, y as f64, period, 4, 0.5);
                    out[y * n + x] = pal.at(s);
                }
            }
            let count = rng.int(10, 60);
            for _ in 0..count {
                let col = random_color(rng);
                let (cx, cy) = (rng.range(0.0, n as f64), rng.range(0.0, n as f64));
                let (ra, rb) = (rng.range(3.0, 30.0), rng.range(3.0, 30.0));
                let th = rng.range(0.0, std::f64::consts::PI);
                let (c, s) = (th.cos(), th.sin());
                let r = ra.max(rb) as i64 + 2;
                for y in (cy as i64 - r)..=(cy as i64 + r) {
                    for x in (cx as i64 - r)..=(cx as i64 + r) {
                        let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                        let (u, v) = ((dx * c + dy * s) / ra, (-dx * s + dy * c) / rb);
                        let d = (u * u + v * v).sqrt();
                        let a = (1.0 - d).clamp(0.0, 0.25) as f32 * 4.0;
                        if a > 0.0 {
                            let i = mirror(y, n as i64) * n + mirror(x, n as i64);
                            for k in 0..3 {
                                out[i][k] += (col[k] - out[i][k]) * a;
                            }
                        }
                    }
                }
            }
        }
        Kind::Gradient => {
            let th = rng.range(0.0, std::f64::consts::TAU);
            let (c, s) = (th.cos(), th.sin());
            let radial = rng.chance(0.4);
            let (cx, cy) = (rng.range(0.0, n as f64), rng.range(0.0, n as f64));
            let reps = rng.range(0.5, 3.0);
            for y in 0..n {
                for x in 0..n {
                    let (xf, yf) = (x as f64, y as f64);
                    let t = if radial {
                        ((xf - cx).hypot(yf - cy) / n as f64 * reps).fract()
                    } else {
                        (((xf * c + yf * s) / n as f64 * reps).rem_euclid(1.0) * 2.0 - 1.0).abs()
                    };
                    let w = fbm(seed, grad, xf, yf, 32.0, 5, 0.6);
                    out[y * n + x] = pal.at(0.7 * t + 0.3 * w);
                }
            }
        }
    }
    out
}

/// Adds fine multi-octave luminance and colour detail so every region has trackable texture.
fn add_detail(rng: &mut Rng, img: &mut [[f32; 3]], n: usize) {
    let seed = rng.next_u64();
    let amp = rng.range(0.06, 0.18) as f32;
    let period = rng.range(3.0, 10.0);
    let grad = rng.chance(0.5);
    for y in 0..n {
        for x in 0..n {
            let d = (fbm(seed, grad, x as f64, y as f64, period, 3, 0.6) - 0.5) as f32 * 2.0 * amp;
            let p = &mut img[y * n + x];
            for c in p.iter_mut() {
                *c = (*c * (1.0 + d) + 0.5 * d).clamp(0.0, 1.0);
            }
        }
    }
}

/// A random procedural texture (one of the kinds, or a noise-masked mixture of two).
pub fn procedural(rng: &mut Rng) -> Texture {
    let n = TEX_SIZE;
    let kinds = [
        Kind::Noise,
        Kind::Stripes,
        Kind::Checkers,
        Kind::Blobs,
        Kind::Gradient,
    ];
    let mut img = gen_kind(kinds[rng.below(kinds.len())], rng, n);
    if rng.chance(0.3) {
        let other = gen_kind(kinds[rng.below(kinds.len())], rng, n);
        let seed = rng.next_u64();
        let period = rng.range(24.0, 96.0);
        let thr = rng.range(0.35, 0.65);
        for y in 0..n {
            for x in 0..n {
                let m = fbm(seed, false, x as f64, y as f64, period, 4, 0.5);
                let a = ((m - thr) * 12.0).clamp(-0.5, 0.5) as f32 + 0.5;
                let (p, q) = (&mut img[y * n + x], other[y * n + x]);
                for c in 0..3 {
                    p[c] += (q[c] - p[c]) * a;
                }
            }
        }
    }
    add_detail(rng, &mut img, n);
    Texture::new(n, img)
}

/// The image files (JPEG, PNG) of a textures folder, sorted (for determinism).
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?;
    let mut out = Vec::new();
    for e in rd {
        let e = e.map_err(|e| Error::io(dir, e))?;
        let p = e.path();
        let ext = p
            .extension()
            .and_then(|x| x.to_str())
            .map(|x| x.to_ascii_lowercase());
        if matches!(ext.as_deref(), Some("jpg" | "jpeg" | "png")) && p.is_file() {
            out.push(p);
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(Error::Invalid(format!(
            "{}: textures folder holds no JPEG or PNG images",
            dir.display()
        )));
    }
    Ok(out)
}

/// A random square crop of a photograph, resized to the texture size.
pub fn photo(rng: &mut Rng, path: &Path) -> Result<Texture> {
    let img = crate::io::imageio::read_rgb(path)?;
    let (w, h) = img.dimensions();
    if w < 8 || h < 8 {
        return Err(Error::format(
            path,
            format!("texture image is {w}x{h}, at least 8x8 needed"),
        ));
    }
    let side = ((w.min(h) as f64) * rng.range(0.35, 1.0)).max(8.0) as u32;
    let side = side.min(w).min(h);
    let x0 = rng.below((w - side + 1) as usize) as u32;
    let y0 = rng.below((h - side + 1) as usize) as u32;
    let crop = image::imageops::crop_imm(&img, x0, y0, side, side).to_image();
    let n = TEX_SIZE as u32;
    let res = image::imageops::resize(&crop, n, n, image::imageops::FilterType::Triangle);
    let flip = rng.chance(0.5);
    let mut data = Vec::with_capacity(TEX_SIZE * TEX_SIZE);
    for y in 0..n {
        for x in 0..n {
            let xx = if flip { n - 1 - x } else { x };
            let p = res.get_pixel(xx, y).0;
            // Textures hold display values (like the procedural ones); shading scales them.
            data.push([
                p[0] as f32 / 255.0,
                p[1] as f32 / 255.0,
                p[2] as f32 / 255.0,
            ]);
        }
    }
    Ok(Texture::new(TEX_SIZE, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synth_texture_gradients_are_unit() {
        for (k, &(c, s)) in GRADS.iter().enumerate() {
            let a = k as f64 * std::f64::consts::TAU / 16.0;
            assert!(
                (c - a.cos()).abs() < 1e-12 && (s - a.sin()).abs() < 1e-12,
                "{k}"
            );
        }
    }

    #[test]
    fn synth_texture_mip_and_mirror() {
        let n = 8;
        let data: Vec<[f32; 3]> = (0..n * n).map(|i| [(i % n) as f32, 0.0, 0.0]).collect();
        let t = Texture::new(n, data);
        assert_eq!(t.levels.len(), 4);
        // texel centre of column 3 at the base level
        assert!((t.sample(3.5, 0.5, 1.0)[0] - 3.0).abs() < 1e-5);
        // mirrored: column 8 maps to column 7, column -1 to column 0
        assert!((t.sample(8.5, 0.5, 1.0)[0] - 7.0).abs() < 1e-5);
        assert!((t.sample(-0.5, 0.5, 1.0)[0] - 0.0).abs() < 1e-5);
        // coarsest level is the mean
        assert!((t.sample(1.0, 1.0, 1e9)[0] - 3.5).abs() < 1e-5);
    }

    #[test]
    fn synth_texture_procedural_in_range() {
        let mut r = Rng::new(3);
        for _ in 0..6 {
            let t = procedural(&mut r);
            let base = &t.levels[0].data;
            assert!(base.iter().flatten().all(|c| (0.0..=1.0).contains(c)));
            // has texture: the variance is non-trivial
            let m: f32 = base.iter().map(|p| p[1]).sum::<f32>() / base.len() as f32;
            let v: f32 = base.iter().map(|p| (p[1] - m).powi(2)).sum::<f32>() / base.len() as f32;
            assert!(v > 1e-5, "flat texture");
        }
    }
}
