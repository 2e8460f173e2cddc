//! Image resizing exactly as Pillow's `Image.resize(size, Image.LANCZOS)` does it for 8-bit RGB
//! (Pillow's `Resample.c`): separable Lanczos-3 (support widened by the downscale factor),
//! coefficients in 22-bit fixed point, the horizontal pass first, each pass rounded to 8 bits.
//!
//! PointSt3R's (DUSt3R's) image loading resizes with PIL's LANCZOS and so does our reference
//! tracker: the same bytes reach the network in Rust and in Python.

use image::RgbImage;

const PRECISION_BITS: u32 = 32 - 8 - 2;

fn sinc(x: f64) -> f64 {
    if x == 0.0 {
        1.0
    } else {
        let x = x * std::f64::consts::PI;
        x.sin() / x
    }
}

fn lanczos(x: f64) -> f64 {
    if (-3.0..3.0).contains(&x) {
        sinc(x) * sinc(x / 3.0)
    } else {
        0.0
    }
}

/// Per output pixel: first input index, tap count, and fixed-point weights (`ksize` each).
struct Coeffs {
    ksize: usize,
    bounds: Vec<(usize, usize)>,
    k: Vec<i32>,
}

fn coeffs(in_size: usize, out_size: usize) -> Coeffs {
    let scale = in_size as f64 / out_size as f64;
    let filterscale = scale.max(1.0);
    let support = 3.0 * filterscale;
    let ksize = support.ceil() as usize * 2 + 1;
    let mut bounds = Vec::with_capacity(out_size);
    let mut k = vec![0i32; out_size * ksize];
    let mut w = vec![0f64; ksize];
    for xx in 0..out_size {
        let center = (xx as f64 + 0.5) * scale;
        let ss = 1.0 / filterscale;
        // C's (int) truncates toward zero.
        let xmin = ((center - support + 0.5) as i64).max(0) as usize;
        let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
        let n = xmax.saturating_sub(xmin);
        let mut ww = 0.0;
        for (x, wx) in w.iter_mut().enumerate().take(n) {
            *wx = lanczos((x as f64 + xmin as f64 - center + 0.5) * ss);
            ww += *wx;
        }
        let row = &mut k[xx * ksize..(xx + 1) * ksize];
        for x in 0..n {
            let v = if ww != 0.0 { w[x] / ww } else { w[x] };
            let f = v * f64::from(1u32 << PRECISION_BITS);
            row[x] = if v < 0.0 {
                (-0.5 + f) as i32
            } else {
                (0.5 + f) as i32
            };
        }
        bounds.push((xmin, n));
    }
    Coeffs { ksize, bounds, k }
}

#[inline]
fn clip8(v: i32) -> u8 {
    if v >= (1 << PRECISION_BITS << 8) {
        255
    } else if v <= 0 {
        0
    } else {
        (v >> PRECISION_BITS) as u8
    }
}

/// Resizes `img` to `w` x `h` as Pillow's `img.resize((w, h), Image.LANCZOS)`.
pub fn resize_lanczos_pil<C: std::ops::Deref<Target = [u8]>>(
    img: &image::ImageBuffer<image::Rgb<u8>, C>,
    w: u32,
    h: u32,
) -> RgbImage {
    let (iw, ih) = (img.width() as usize, img.height() as usize);
    let (ow, oh) = (w as usize, h as usize);
    let src: &[u8] = img.as_raw();
    if (iw, ih) == (ow, oh) || ow == 0 || oh == 0 || iw == 0 || ih == 0 {
        return if (iw, ih) == (ow, oh) {
            RgbImage::from_raw(w, h, src[..iw * ih * 3].to_vec()).expect("sized as the input")
        } else {
            RgbImage::new(w, h)
        };
    }
    let half = 1i32 << (PRECISION_BITS - 1);
    // Horizontal pass (only when the width changes), over the rows the vertical pass reads.
    let cv = coeffs(ih, oh);
    let (y0, y1) = if ih != oh {
        let first = cv.bounds[0].0;
        let last = cv.bounds.iter().map(|&(a, n)| a + n).max().unwrap_or(ih);
        (first, last)
    } else {
        (0, ih)
    };
    let tmp_h = y1 - y0;
    let tmp: Vec<u8> = if iw != ow {
        let ch = coeffs(iw, ow);
        let mut tmp = vec![0u8; ow * tmp_h * 3];
        for yy in 0..tmp_h {
            let row = &src[(yy + y0) * iw * 3..(yy + y0 + 1) * iw * 3];
            for xx in 0..ow {
                let (xmin, n) = ch.bounds[xx];
                let k = &ch.k[xx * ch.ksize..xx * ch.ksize + n];
                let mut s = [half; 3];
                for (x, &kx) in k.iter().enumerate() {
                    let p = &row[(x + xmin) * 3..(x + xmin) * 3 + 3];
                    for c in 0..3 {
                        s[c] += i32::from(p[c]) * kx;
                    }
                }
                let o = &mut tmp[(yy * ow + xx) * 3..(yy * ow + xx) * 3 + 3];
                for c in 0..3 {
                    o[c] = clip8(s[c]);
                }
            }
        }
        tmp
    } else {
        src[y0 * iw * 3..y1 * iw * 3].to_vec()
    };
    if ih == oh {
        return RgbImage::from_raw(w, h, tmp).expect("sized for the output");
    }
    let mut out = vec![0u8; ow * oh * 3];
    for yy in 0..oh {
        let (ymin, n) = cv.bounds[yy];
        let ymin = ymin - y0;
        let k = &cv.k[yy * cv.ksize..yy * cv.ksize + n];
        for xx in 0..ow {
            let mut s = [half; 3];
            for (y, &ky) in k.iter().enumerate() {
                let p = &tmp[((y + ymin) * ow + xx) * 3..((y + ymin) * ow + xx) * 3 + 3];
                for c in 0..3 {
                    s[c] += i32::from(p[c]) * ky;
                }
            }
            let o = &mut out[(yy * ow + xx) * 3..(yy * ow + xx) * 3 + 3];
            for c in 0..3 {
                o[c] = clip8(s[c]);
            }
        }
    }
    RgbImage::from_raw(w, h, out).expect("sized for the output")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_and_constant_images() {
        let img = RgbImage::from_fn(7, 5, |x, y| image::Rgb([x as u8 * 30, y as u8 * 40, 9]));
        assert_eq!(resize_lanczos_pil(&img, 7, 5), img);
        // Normalised weights keep a constant image constant, up- or downscaled.
        let flat = RgbImage::from_pixel(40, 30, image::Rgb([200, 17, 90]));
        for (w, h) in [(20, 15), (64, 48), (13, 30), (40, 7)] {
            let r = resize_lanczos_pil(&flat, w, h);
            assert!(r.pixels().all(|p| p.0 == [200, 17, 90]), "{w}x{h}");
        }
    }
}
