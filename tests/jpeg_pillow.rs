//! JPEG frames decode byte-identically to Pillow (`np.asarray(Image.open(f).convert("RGB"))`),
//! the decoding of the official pipelines: fixtures written and decoded by
//! tests/fixtures/jpeg/make_jpeg.py (Pillow and OpenCV, both libjpeg-turbo), in every chroma
//! subsampling, progressive, optimised, with restart markers, grayscale and CMYK; and the
//! bundled clip's frames, decoded and resized, equal the Pillow-decoded and -resized frames of models/golden/small_clip.npz.

use std::path::{Path, PathBuf};

use pointst3r::io::imageio::{decode_rgb, read_rgb};
use pointst3r::io::npz::NpzReader;
use pointst3r::runtime::resize::resize_lanczos_pil;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

fn differing(a: &[u8], b: &[u8]) -> (usize, i32) {
    let n = a.iter().zip(b).filter(|(x, y)| x != y).count();
    let m = a
        .iter()
        .zip(b)
        .map(|(x, y)| (*x as i32 - *y as i32).abs())
        .max()
        .unwrap_or(0);
    (n, m)
}

#[test]
fn every_fixture_equals_pillow_byte_for_byte() {
    let dir = root().join("tests/fixtures/jpeg");
    let mut checked = Vec::new();
    let mut names: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "jpg"))
        .filter(|p| !p.ends_with("truncated.jpg"))
        .collect();
    names.sort();
    let mut bad = Vec::new();
    for p in &names {
        let got = read_rgb(p).unwrap();
        let want = image::open(p.with_extension("png")).unwrap().to_rgb8();
        assert_eq!(got.dimensions(), want.dimensions(), "{}", p.display());
        let (n, m) = differing(got.as_raw(), want.as_raw());
        if n > 0 {
            bad.push(format!(
                "{}: {n} of {} values differ (max {m})",
                p.display(),
                want.as_raw().len()
            ));
        }
        checked.push(p.file_name().unwrap().to_string_lossy().to_string());
    }
    assert!(bad.is_empty(), "{bad:#?}");
    for kind in [
        "444",
        "422",
        "420",
        "440_cv2",
        "411_cv2",
        "progressive",
        "optimized",
        "gray",
        "cmyk",
    ] {
        for img in ["synth", "clip"] {
            let name = format!("{img}_{kind}.jpg");
            assert!(checked.contains(&name), "fixture {name} missing");
        }
    }
    assert!(checked.contains(&"synth_restart.jpg".to_string()));
}

#[test]
fn a_truncated_jpeg_is_refused_naming_the_file() {
    let p = root().join("tests/fixtures/jpeg/truncated.jpg");
    let e = read_rgb(&p).unwrap_err().to_string();
    assert!(
        e.contains("truncated.jpg") && e.contains("truncated file"),
        "{e}"
    );
    // Every cut of a real file is an error or a full-size image, never a panic.
    let bytes = std::fs::read(root().join("tests/fixtures/jpeg/synth_progressive.jpg")).unwrap();
    for cut in (0..bytes.len()).step_by(97) {
        if let Ok(img) = decode_rgb(&bytes[..cut]) {
            panic!(
                "cut at {cut} of {} decoded as {:?}",
                bytes.len(),
                img.dimensions()
            );
        }
    }
    // Flipped bytes in the entropy-coded data: libjpeg (and Pillow) decode what they can.
    let mut flipped = bytes.clone();
    let n = flipped.len();
    for i in (n / 2..n - 2).step_by(31) {
        flipped[i] ^= 0x5A;
    }
    let _ = decode_rgb(&flipped);
}

#[test]
fn the_bundled_clip_decodes_as_in_the_pytorch_golden() {
    let mut z = NpzReader::open(root().join("models/golden/small_clip.npz")).unwrap();
    let a = z.read("frames").unwrap();
    let (t, h, w) = (a.shape[0], a.shape[1], a.shape[2]);
    let want = a.to_f32().unwrap();
    for k in 0..t {
        let frame = read_rgb(&root().join(format!("assets/clip/{k:05}.jpg"))).unwrap();
        // The golden's frames are Pillow's decode, then Pillow's LANCZOS resize to the model's size.
        let got = resize_lanczos_pil(&frame, w as u32, h as u32);
        let want: Vec<u8> = want
            .index_axis(ndarray::Axis(0), k)
            .iter()
            .map(|v| *v as u8)
            .collect();
        let (n, m) = differing(got.as_raw(), &want);
        assert_eq!(n, 0, "frame {k}: {n} values differ from Pillow's (max {m})");
    }
}

/// Why the JPEG decoder matters: the `image` crate's own decoder (zune-jpeg), which frames went
/// through before, is not libjpeg-turbo and differs from Pillow on these files (this also shows
/// the byte comparison above can fail).
#[test]
fn the_image_crates_decoder_differs_from_pillow() {
    let dir = root().join("tests/fixtures/jpeg");
    let (mut diff, mut total, mut worst) = (0, 0, 0);
    for name in ["clip_420", "clip_422", "clip_444", "clip_progressive"] {
        let p = dir.join(format!("{name}.jpg"));
        let theirs = image::open(&p).unwrap().to_rgb8();
        let want = image::open(dir.join(format!("{name}.png")))
            .unwrap()
            .to_rgb8();
        let (n, m) = differing(theirs.as_raw(), want.as_raw());
        diff += n;
        total += want.as_raw().len();
        worst = worst.max(m);
    }
    eprintln!(
        "image crate vs Pillow: {diff} of {total} values differ ({:.1} %), max {worst}",
        100.0 * diff as f64 / total as f64
    );
    assert!(diff > 0);
}
