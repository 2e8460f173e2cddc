//! The Rust runtime against the PyTorch golden files (models/golden, written by
//! `python -m pointst3r_net golden`): encoder tokens, descriptors, and end-to-end tracks.

use std::path::{Path, PathBuf};

use pointst3r::npz::NpzReader;
use pointst3r::runtime::{Bundle, ModelTracker, Network};

fn golden() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/golden")
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn rgb(frames: &ndarray::ArrayD<f32>, t: usize) -> image::RgbImage {
    let (h, w) = (frames.shape()[1], frames.shape()[2]);
    let mut img = image::RgbImage::new(w as u32, h as u32);
    for y in 0..h {
        for x in 0..w {
            let p = [0, 1, 2].map(|c| frames[[t, y, x, c]] as u8);
            img.put_pixel(x as u32, y as u32, image::Rgb(p));
        }
    }
    img
}

#[test]
fn descriptors_match_pytorch() {
    let net = Network::load(&Bundle::open(golden().join("tiny")).unwrap()).unwrap();
    let mut z = NpzReader::open(golden().join("tiny_pair.npz")).unwrap();
    let rgb1 = z.read_f32("rgb1", 3).unwrap();
    let rgb2 = z.read_f32("rgb2", 3).unwrap();
    let to_img = |a: &ndarray::ArrayD<f32>| rgb(&a.clone().insert_axis(ndarray::Axis(0)), 0);
    let t1 = net.encode(&to_img(&rgb1)).unwrap();
    let t2 = net.encode(&to_img(&rgb2)).unwrap();
    let out = net.decode(&t1, &t2).unwrap();
    let d1 = z.read_f32("desc1", 4).unwrap();
    let d2 = z.read_f32("desc2", 4).unwrap();
    let v1 = z.read_f32("vis1", 3).unwrap();
    let e1 = max_diff(out.desc1(), d1.as_slice().unwrap());
    let e2 = max_diff(out.desc2(), d2.as_slice().unwrap());
    let ev = max_diff(out.vis1().unwrap(), v1.as_slice().unwrap());
    eprintln!("max abs diff: desc1 {e1:e}, desc2 {e2:e}, vis1 {ev:e}");
    assert!(
        e1 < 1e-4 && e2 < 1e-4 && ev < 1e-4,
        "desc1 {e1}, desc2 {e2}, vis1 {ev}"
    );
}

#[test]
fn tracks_match_the_reference_tracker() {
    let net = Network::load(&Bundle::open(golden().join("tiny")).unwrap()).unwrap();
    let mut tracker = ModelTracker::new(net);
    let mut z = NpzReader::open(golden().join("tiny_video.npz")).unwrap();
    let frames = z.read_f32("frames", 4).unwrap();
    let queries = z.read_f32("queries", 2).unwrap();
    let want = z.read_f32("tracks", 3).unwrap();
    let visible = z.read_bool("visible", 2).unwrap();
    let margin = z.read_f32("sim_margin", 2).unwrap();
    let t_len = frames.shape()[0];
    let tokens: Vec<_> = (0..t_len)
        .map(|t| tracker.network().encode(&rgb(&frames, t)).unwrap())
        .collect();
    // Golden queries are (t, x, y) in network pixels (centres at integers); frames are at the
    // network's size, so raster coordinates are those + 0.5.
    let q: Vec<[f32; 3]> = queries
        .outer_iter()
        .map(|r| [r[0], r[1] + 0.5, r[2] + 0.5])
        .collect();
    let pred = tracker.track(&tokens, (64, 48), &q).unwrap();
    let (mut same, mut compared) = (0, 0);
    for i in 0..q.len() {
        for t in 0..t_len {
            if margin[[i, t]] > 1e-4 {
                compared += 1;
                let ok = (pred.tracks[[i, t, 0]] - 0.5 - want[[i, t, 0]]).abs() < 1e-4
                    && (pred.tracks[[i, t, 1]] - 0.5 - want[[i, t, 1]]).abs() < 1e-4;
                same += usize::from(ok);
            }
            assert_eq!(
                !pred.occluded[[i, t]],
                visible[[i, t]],
                "visibility of query {i} frame {t}"
            );
        }
    }
    assert!(compared > 0);
    assert_eq!(
        same, compared,
        "identical argmax on every point with a clear margin"
    );
}
