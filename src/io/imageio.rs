//! Decoding frames and images to RGB8, the way the reference pipelines do.
//!
//! JPEG goes through libjpeg-turbo (the decoder of mozjpeg, built from source by the
//! `mozjpeg-sys` crate: plain C, no assembler), with the settings Pillow uses (ISLOW inverse
//! DCT, fancy upsampling), so a frame is byte-identical to
//! `np.asarray(PIL.Image.open(f).convert("RGB"))`, which is what the official scripts (and
//! OpenCV / torchvision, also libjpeg-turbo) feed the network. The `image` crate's JPEG decoder
//! differs from libjpeg-turbo on about a tenth of the values of a photograph (up to 4 levels).
//! Grayscale JPEGs are replicated to RGB; CMYK / YCCK ones are converted exactly as Pillow's
//! `convert("RGB")` does (Adobe polarity). A file cut short is refused (Pillow refuses it too;
//! libjpeg on its own would fill the missing rows with grey and only warn).
//!
//! PNG and GIF go through the `image` crate (lossless formats: every decoder agrees).

use std::io::{BufRead, Read};
use std::panic::AssertUnwindSafe;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use image::RgbImage;
use mozjpeg::ColorSpace;

use crate::error::{Error, Result};

/// The largest image decoded, in pixels: Pillow's decompression-bomb limit
/// (`2 * Image.MAX_IMAGE_PIXELS`). Checked from the header, before anything is allocated.
pub const MAX_PIXELS: u64 = 2 * 89_478_485;

/// Whether `bytes` start like a JPEG file (Pillow's test: `FF D8 FF`).
pub fn is_jpeg(bytes: &[u8]) -> bool {
    bytes.starts_with(&[0xFF, 0xD8, 0xFF])
}

/// Reads and decodes the image file `path` to RGB8.
pub fn read_rgb(path: &Path) -> Result<RgbImage> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    decode_rgb(&bytes).map_err(|msg| Error::format(path, format!("cannot decode image: {msg}")))
}

/// Decodes an encoded image (JPEG, PNG, GIF) to RGB8. The error is a message for the caller to
/// put next to the file (and field) the bytes came from.
pub fn decode_rgb(bytes: &[u8]) -> std::result::Result<RgbImage, String> {
    if is_jpeg(bytes) {
        return decode_jpeg(bytes);
    }
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| e.to_string())?;
    let (w, h) = reader.into_dimensions().map_err(|e| e.to_string())?;
    check_size(w as u64, h as u64)?;
    let img = image::load_from_memory(bytes).map_err(|e| e.to_string())?;
    Ok(img.to_rgb8())
}

/// (width, height) of an encoded image, from its header alone.
pub fn decoded_size(bytes: &[u8]) -> std::result::Result<(u32, u32), String> {
    if is_jpeg(bytes) {
        let (data, _) = Source::new(bytes);
        return guarded(move || {
            let d = mozjpeg::Decompress::new_reader(data)?;
            Ok((d.width() as u32, d.height() as u32))
        });
    }
    image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| e.to_string())?
        .into_dimensions()
        .map_err(|e| format!("not a readable image: {e}"))
}

fn check_size(w: u64, h: u64) -> std::result::Result<(), String> {
    if w == 0 || h == 0 {
        return Err(format!("the image is {w}x{h}"));
    }
    if w * h > MAX_PIXELS {
        return Err(format!(
            "the image is {w}x{h} = {} pixels, more than the {MAX_PIXELS} decoded at most \
             (Pillow's decompression-bomb limit)",
            w * h
        ));
    }
    Ok(())
}

/// The JPEG bytes as libjpeg reads them, noting whether libjpeg asked for data past the end
/// (the file is cut short: libjpeg then warns, fakes an end-of-image marker and decodes grey).
struct Source<'a> {
    data: &'a [u8],
    ran_out: Arc<AtomicBool>,
}

impl<'a> Source<'a> {
    fn new(data: &'a [u8]) -> (Self, Arc<AtomicBool>) {
        let ran_out = Arc::new(AtomicBool::new(false));
        (
            Source {
                data,
                ran_out: ran_out.clone(),
            },
            ran_out,
        )
    }
}

impl Read for Source<'_> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.data.read(buf)?;
        if n == 0 && !buf.is_empty() {
            self.ran_out.store(true, Ordering::Relaxed);
        }
        Ok(n)
    }
}

impl BufRead for Source<'_> {
    fn fill_buf(&mut self) -> std::io::Result<&[u8]> {
        if self.data.is_empty() {
            self.ran_out.store(true, Ordering::Relaxed);
        }
        Ok(self.data)
    }

    fn consume(&mut self, amt: usize) {
        self.data = &self.data[amt.min(self.data.len())..];
    }
}

/// Runs libjpeg work, turning its fatal errors (raised as unwinds by the `mozjpeg` crate's
/// error manager, with libjpeg's message) and I/O errors into messages.
fn guarded<T>(f: impl FnOnce() -> std::io::Result<T>) -> std::result::Result<T, String> {
    match std::panic::catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(v)) => Ok(v),
        Ok(Err(e)) => Err(format!("libjpeg-turbo: {e}")),
        Err(payload) => Err(payload
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "libjpeg-turbo failed".into())
            .replace("libjpeg fatal error: ", "libjpeg-turbo: ")),
    }
}

fn decode_jpeg(bytes: &[u8]) -> std::result::Result<RgbImage, String> {
    let (src, ran_out) = Source::new(bytes);
    let decoded = guarded(move || {
        let d = mozjpeg::Decompress::new_reader(src)?;
        let (w, h) = (d.width(), d.height());
        check_size(w as u64, h as u64)
            .map_err(|m| std::io::Error::new(std::io::ErrorKind::InvalidData, m))?;
        let cmyk = matches!(d.color_space(), ColorSpace::JCS_CMYK | ColorSpace::JCS_YCCK);
        let mut started = if cmyk {
            d.to_colorspace(ColorSpace::JCS_CMYK)?
        } else {
            d.rgb()?
        };
        let px: Vec<u8> = started.read_scanlines::<u8>()?;
        started.finish()?;
        Ok((w as u32, h as u32, cmyk, px))
    })?;
    if ran_out.load(Ordering::Relaxed) {
        return Err("the JPEG data ends before its end-of-image marker (truncated file)".into());
    }
    let (w, h, cmyk, px) = decoded;
    let rgb = if cmyk { cmyk_to_rgb(&px) } else { px };
    RgbImage::from_raw(w, h, rgb).ok_or_else(|| "libjpeg-turbo returned too few rows".into())
}

/// Pillow's conversion of a CMYK JPEG to RGB: the samples are read with Adobe polarity
/// (`CMYK;I`: stored inverted) and converted with `cmyk2rgb`
/// (`R = 255 - K' - C' (255 - K') / 255`, rounded as Pillow's `MULDIV255`).
fn cmyk_to_rgb(px: &[u8]) -> Vec<u8> {
    let muldiv255 = |a: u32, b: u32| {
        let t = a * b + 128;
        ((t >> 8) + t) >> 8
    };
    let mut out = Vec::with_capacity(px.len() / 4 * 3);
    for p in px.chunks_exact(4) {
        let k = 255 - p[3] as u32;
        let nk = 255 - k;
        for &v in &p[..3] {
            let c = 255 - v as u32;
            out.push(nk.saturating_sub(muldiv255(c, nk)) as u8);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn jpeg_of(img: &RgbImage) -> Vec<u8> {
        let mut buf = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut buf, 90)
            .encode_image(img)
            .unwrap();
        buf
    }

    #[test]
    fn decodes_what_image_encodes() {
        let img = RgbImage::from_fn(37, 21, |x, y| image::Rgb([x as u8 * 6, y as u8 * 11, 128]));
        let bytes = jpeg_of(&img);
        assert!(is_jpeg(&bytes));
        let got = decode_rgb(&bytes).unwrap();
        assert_eq!(got.dimensions(), (37, 21));
        assert_eq!(decoded_size(&bytes).unwrap(), (37, 21));
        let err = got
            .as_raw()
            .iter()
            .zip(img.as_raw())
            .map(|(a, b)| (*a as i32 - *b as i32).abs())
            .max()
            .unwrap();
        assert!(err < 24, "max error {err}");
    }

    #[test]
    fn bad_jpegs_are_errors_not_panics() {
        let img = RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8 * 3, y as u8 * 5, 7]));
        let bytes = jpeg_of(&img);
        for cut in [3, 20, bytes.len() / 2, bytes.len() - 2] {
            let e = decode_rgb(&bytes[..cut]).unwrap_err();
            assert!(!e.is_empty(), "cut at {cut}");
        }
        let e = decode_rgb(&bytes[..bytes.len() - 2]).unwrap_err();
        assert!(e.contains("truncated"), "{e}");
        // A zero-sized frame header.
        let mut zero = bytes.clone();
        let sof = zero.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
        zero[sof + 5..sof + 9].fill(0);
        let e = decode_rgb(&zero).unwrap_err();
        assert!(e.contains("libjpeg-turbo") || e.contains("0x0"), "{e}");
        // A header claiming 65500 x 65500 (libjpeg's largest) is refused before anything is allocated.
        let mut huge = bytes.clone();
        huge[sof + 5..sof + 9].copy_from_slice(&[0xFF, 0xDC, 0xFF, 0xDC]);
        let e = decode_rgb(&huge).unwrap_err();
        assert!(e.contains("decompression-bomb"), "{e}");
        assert!(decode_rgb(b"\xFF\xD8\xFF").is_err());
        assert!(decode_rgb(b"not an image").is_err());
    }

    #[test]
    fn cmyk_conversion_is_pillows() {
        // Inverted (Adobe) samples: stored 255 = no ink. No ink -> white, full K -> black.
        assert_eq!(cmyk_to_rgb(&[255, 255, 255, 255]), [255, 255, 255]);
        assert_eq!(cmyk_to_rgb(&[255, 255, 255, 0]), [0, 0, 0]);
        // Full cyan, no black: R = 255 - 255 = 0, G = B = 255.
        assert_eq!(cmyk_to_rgb(&[0, 255, 255, 255]), [0, 255, 255]);
        // C' = 100, K' = 50 (stored 155, 205): nk = 205; 205 - round(100 * 205 / 255) = 205 - 80.
        assert_eq!(cmyk_to_rgb(&[155, 255, 255, 205]), [125, 205, 205]);
    }
}
