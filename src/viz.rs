//! Pictures of tracks: points and short trails drawn over the frames, as an animated GIF or a
//! PNG strip. Visible points are filled discs with a dark outline; occluded points are hollow
//! rings, so a person can tell them apart at a glance.

use std::path::Path;

use image::{Rgb, RgbImage, RgbaImage};
use ndarray::{ArrayView2, ArrayView3};

use crate::error::{Error, Result};

/// What to draw and how.
#[derive(Clone, Debug)]
pub struct Style {
    /// Disc radius in output pixels.
    pub radius: f32,
    /// Trail length in frames (0 = no trails).
    pub trail: usize,
    /// Scale applied to frames and coordinates (e.g. 0.5 to halve a GIF's size).
    pub scale: f32,
}

impl Default for Style {
    fn default() -> Self {
        Style {
            radius: 3.0,
            trail: 8,
            scale: 1.0,
        }
    }
}

/// A distinct colour for track `i` (golden-ratio hue walk, full saturation).
pub fn track_colour(i: usize) -> Rgb<u8> {
    let h = (i as f32 * 0.618_034).fract() * 6.0;
    let (s, v) = (0.85f32, 1.0f32);
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    let q = |f: f32| ((f + m) * 255.0).round().clamp(0.0, 255.0) as u8;
    Rgb([q(r), q(g), q(b)])
}

fn blend(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>, alpha: f32) {
    if x < 0 || y < 0 || x >= i64::from(img.width()) || y >= i64::from(img.height()) {
        return;
    }
    let p = img.get_pixel_mut(x as u32, y as u32);
    for k in 0..3 {
        p.0[k] = (f32::from(p.0[k]) * (1.0 - alpha) + f32::from(c.0[k]) * alpha).round() as u8;
    }
}

/// Draws an anti-aliased disc (filled) or ring (hollow) centred at (cx, cy).
fn disc(img: &mut RgbImage, cx: f32, cy: f32, r: f32, c: Rgb<u8>, filled: bool) {
    let ext = (r + 2.0).ceil() as i64;
    let (ix, iy) = (cx.floor() as i64, cy.floor() as i64);
    for y in iy - ext..=iy + ext {
        for x in ix - ext..=ix + ext {
            // Distance from the pixel centre to the disc centre.
            let d = ((x as f32 + 0.5 - cx).powi(2) + (y as f32 + 0.5 - cy).powi(2)).sqrt();
            if filled {
                // Dark outline one pixel wide, then the colour.
                let outline = (r + 1.0 - d + 0.5).clamp(0.0, 1.0);
                blend(img, x, y, Rgb([0, 0, 0]), outline * 0.8);
                let cover = (r - d + 0.5).clamp(0.0, 1.0);
                blend(img, x, y, c, cover);
            } else {
                let cover = (1.0 - (d - r).abs()).clamp(0.0, 1.0);
                blend(img, x, y, c, cover);
            }
        }
    }
}

/// Draws a line segment with a given alpha (simple sampled stroke).
fn segment(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), c: Rgb<u8>, alpha: f32) {
    let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
    let steps = (len * 2.0).ceil().max(1.0) as usize;
    for s in 0..=steps {
        let t = s as f32 / steps as f32;
        let x = a.0 + (b.0 - a.0) * t;
        let y = a.1 + (b.1 - a.1) * t;
        blend(img, x.floor() as i64, y.floor() as i64, c, alpha);
    }
}

/// Draws frame `t` of the tracks over `frame` (already scaled by `style.scale`).
/// `tracks` is `[N, T, 2]` in pixels of the unscaled frame, `occluded` `[N, T]`.
pub fn draw_frame(
    frame: &mut RgbImage,
    tracks: ArrayView3<f32>,
    occluded: ArrayView2<bool>,
    t: usize,
    style: &Style,
) {
    let n = tracks.shape()[0];
    let s = style.scale;
    for i in 0..n {
        let c = track_colour(i);
        let start = t.saturating_sub(style.trail);
        for u in start..t {
            let (p, q) = (
                tracks.slice(ndarray::s![i, u, ..]),
                tracks.slice(ndarray::s![i, u + 1, ..]),
            );
            if occluded[[i, u]]
                || occluded[[i, u + 1]]
                || !p.iter().chain(q.iter()).all(|v| v.is_finite())
            {
                continue;
            }
            let alpha = 0.25 + 0.6 * (u + 1 - start) as f32 / (t - start) as f32;
            segment(frame, (p[0] * s, p[1] * s), (q[0] * s, q[1] * s), c, alpha);
        }
        let (x, y) = (tracks[[i, t, 0]], tracks[[i, t, 1]]);
        if !(x.is_finite() && y.is_finite()) {
            continue;
        }
        disc(frame, x * s, y * s, style.radius, c, !occluded[[i, t]]);
    }
}

fn scaled(frame: RgbImage, scale: f32) -> RgbImage {
    if (scale - 1.0).abs() < 1e-6 {
        return frame;
    }
    let w = ((frame.width() as f32 * scale).round() as u32).max(1);
    let h = ((frame.height() as f32 * scale).round() as u32).max(1);
    image::imageops::resize(&frame, w, h, image::imageops::FilterType::Triangle)
}

/// Renders every frame with its tracks drawn.
pub fn render(
    frames: impl IntoIterator<Item = Result<RgbImage>>,
    tracks: ArrayView3<f32>,
    occluded: ArrayView2<bool>,
    style: &Style,
) -> Result<Vec<RgbImage>> {
    let mut out = Vec::new();
    for (t, f) in frames.into_iter().enumerate() {
        if t >= tracks.shape()[1] {
            break;
        }
        let mut img = scaled(f?, style.scale);
        draw_frame(&mut img, tracks, occluded, t, style);
        out.push(img);
    }
    Ok(out)
}

/// Writes frames as an animated GIF (looping, `fps` frames per second), atomically
/// (`<path>.partial`, then renamed).
pub fn write_gif(path: &Path, frames: &[RgbImage], fps: u32) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    use std::io::Write;
    crate::io::write_atomic_with(path, |tmp| {
        let file = std::fs::File::create(tmp).map_err(|e| Error::io(tmp, e))?;
        let mut w = std::io::BufWriter::new(file);
        {
            let mut enc = GifEncoder::new_with_speed(&mut w, 10);
            enc.set_repeat(Repeat::Infinite)
                .map_err(|e| Error::format(path, e.to_string()))?;
            let delay = image::Delay::from_numer_denom_ms(1000, fps.max(1));
            for f in frames {
                let rgba: RgbaImage = image::DynamicImage::ImageRgb8(f.clone()).to_rgba8();
                enc.encode_frame(image::Frame::from_parts(rgba, 0, 0, delay))
                    .map_err(|e| Error::format(path, e.to_string()))?;
            }
        }
        w.flush().map_err(|e| Error::io(tmp, e))
    })
}

/// Tiles up to `count` evenly spaced frames into a grid of `cols` columns.
pub fn strip(frames: &[RgbImage], count: usize, cols: usize) -> Option<RgbImage> {
    let first = frames.first()?;
    let count = count.clamp(1, frames.len());
    let cols = cols.clamp(1, count);
    let rows = count.div_ceil(cols);
    let (w, h) = first.dimensions();
    let gap = 4u32;
    let mut out = RgbImage::from_pixel(
        cols as u32 * (w + gap) - gap,
        rows as u32 * (h + gap) - gap,
        Rgb([255, 255, 255]),
    );
    for k in 0..count {
        let idx = if count == 1 {
            0
        } else {
            k * (frames.len() - 1) / (count - 1)
        };
        let (cx, cy) = ((k % cols) as u32 * (w + gap), (k / cols) as u32 * (h + gap));
        image::imageops::overlay(&mut out, &frames[idx], i64::from(cx), i64::from(cy));
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, Array3};

    #[test]
    fn visible_is_filled_occluded_is_hollow() {
        let mut tracks = Array3::<f32>::zeros((2, 1, 2));
        tracks[[0, 0, 0]] = 10.0;
        tracks[[0, 0, 1]] = 10.0;
        tracks[[1, 0, 0]] = 30.0;
        tracks[[1, 0, 1]] = 10.0;
        let mut occ = Array2::from_elem((2, 1), false);
        occ[[1, 0]] = true;
        let mut img = RgbImage::new(40, 20);
        let style = Style {
            radius: 4.0,
            trail: 0,
            scale: 1.0,
        };
        draw_frame(&mut img, tracks.view(), occ.view(), 0, &style);
        // Centre of the visible disc is coloured; centre of the occluded ring stays black.
        assert_ne!(img.get_pixel(10, 10).0, [0, 0, 0]);
        assert_eq!(img.get_pixel(30, 10).0, [0, 0, 0]);
        // The ring itself is drawn at radius 4.
        assert_ne!(img.get_pixel(34, 10).0, [0, 0, 0]);
    }

    #[test]
    fn non_finite_points_are_skipped_and_offscreen_is_safe() {
        let mut tracks = Array3::<f32>::from_elem((2, 2, 2), f32::NAN);
        tracks[[1, 0, 0]] = -100.0;
        tracks[[1, 0, 1]] = 1e9;
        tracks[[1, 1, 0]] = 5.0;
        tracks[[1, 1, 1]] = 5.0;
        let occ = Array2::from_elem((2, 2), false);
        let mut img = RgbImage::new(8, 8);
        draw_frame(&mut img, tracks.view(), occ.view(), 1, &Style::default());
    }

    #[test]
    fn strip_and_gif() {
        let frames: Vec<RgbImage> = (0..5)
            .map(|i| RgbImage::from_pixel(6, 4, Rgb([i * 40, 0, 0])))
            .collect();
        let s = strip(&frames, 3, 3).unwrap();
        assert_eq!(s.dimensions(), (3 * 6 + 2 * 4, 4));
        assert_eq!(s.get_pixel(0, 0).0[0], 0);
        assert_eq!(s.get_pixel(2 * 10, 0).0[0], 160);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.gif");
        write_gif(&p, &frames, 10).unwrap();
        let decoded = image::open(&p).unwrap();
        assert_eq!(decoded.width(), 6);
    }

    #[test]
    fn colours_are_distinct() {
        let c: Vec<_> = (0..8).map(track_colour).collect();
        for i in 0..8 {
            for j in i + 1..8 {
                assert_ne!(c[i], c[j]);
            }
        }
    }
}
