//! The committed default bundle (models/pointst3r-small) against the PyTorch reference on the
//! bundled clip (models/golden/small_clip.npz, written by
//! `python -m pointst3r_net golden --model-checkpoint ... --name small`): descriptors, the
//! visibility logits, and the reference tracker's tracks.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use pointst3r::io::npz::NpzReader;
use pointst3r::{Bundle, Network, PointTracker, Query, TrackerOptions};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

fn frames(z: &mut NpzReader) -> Vec<image::RgbImage> {
    let a = z.read("frames").unwrap();
    let shape = a.shape.clone();
    let (t, h, w) = (shape[0], shape[1], shape[2]);
    let bytes = a.to_f32().unwrap();
    (0..t)
        .map(|k| {
            image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
                let p = [0, 1, 2].map(|c| bytes[[k, y as usize, x as usize, c]] as u8);
                image::Rgb(p)
            })
        })
        .collect()
}

#[test]
fn committed_model_matches_pytorch() {
    let bundle = Bundle::open(root().join("models/pointst3r-small")).unwrap();
    let net = Arc::new(Network::load(&bundle).unwrap());
    let mut z = NpzReader::open(root().join("models/golden/small_clip.npz")).unwrap();
    let images = frames(&mut z);
    assert_eq!(images[0].dimensions(), net.input_size());
    // One pair: descriptors at the sampled pixels and the visibility logits.
    let a = net.encode(&images[0]).unwrap();
    let b = net.encode(&images[5]).unwrap();
    let out = net.decode(&a, &b).unwrap();
    let pixels = z.read("pixels").unwrap().to_f64().unwrap();
    let d1 = z.read_f32("desc1_at", 2).unwrap();
    let d2 = z.read_f32("desc2_at", 2).unwrap();
    let vis = z.read_f32("vis1", 2).unwrap();
    let c = net.desc_dim();
    assert!(!net.planar(), "this test reads [H, W, C] descriptors");
    let (mut e1, mut e2) = (0f32, 0f32);
    for (k, &p) in pixels.iter().enumerate() {
        let p = p as usize;
        for ch in 0..c {
            e1 = e1.max((out.desc1()[p * c + ch] - d1[[k, ch]]).abs());
            e2 = e2.max((out.desc2()[p * c + ch] - d2[[k, ch]]).abs());
        }
    }
    let ev = out
        .vis1()
        .unwrap()
        .iter()
        .zip(vis.iter())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    eprintln!("max abs diff: desc1 {e1:e}, desc2 {e2:e}, vis1 {ev:e}");
    assert!(
        e1 < 1e-4 && e2 < 1e-4 && ev < 1e-3,
        "desc1 {e1}, desc2 {e2}, vis1 {ev}"
    );

    // The reference tracker's tracks on the six frames.
    let q = z.read_f32("queries", 2).unwrap();
    let want = z.read_f32("tracks", 3).unwrap();
    let visible = z.read_bool("visible", 2).unwrap();
    let margin = z.read_f32("sim_margin", 2).unwrap();
    let queries: Vec<Query> = q
        .outer_iter()
        .map(|r| Query {
            t: r[0] as usize,
            x: r[1] + 0.5,
            y: r[2] + 0.5,
        })
        .collect();
    let mut tracker = PointTracker::new(
        net.clone(),
        images[0].dimensions(),
        &queries,
        TrackerOptions::default(),
    )
    .unwrap();
    tracker.push_frames(&images).unwrap();
    let tracks = tracker.tracks().unwrap();
    let (mut same, mut compared, mut vis_same) = (0, 0, 0);
    for i in 0..queries.len() {
        for t in 0..images.len() {
            let p = tracks.get(i, t);
            vis_same += usize::from(p.visible == visible[[i, t]]);
            if margin[[i, t]] > 1e-4 {
                compared += 1;
                let ok = (p.x - 0.5 - want[[i, t, 0]]).abs() < 1e-3
                    && (p.y - 0.5 - want[[i, t, 1]]).abs() < 1e-3;
                same += usize::from(ok);
            }
        }
    }
    let total = queries.len() * images.len();
    eprintln!("same argmax {same}/{compared} (clear margins), same visibility {vis_same}/{total}");
    assert!(compared >= total / 2);
    assert_eq!(
        same, compared,
        "identical argmax wherever the best match is clear"
    );
    assert_eq!(vis_same, total);
}

/// On AVX-512 and AVX2 + FMA CPUs every attention block of the committed bundles runs as one fused op
/// (`src/runtime/ops/attention.rs`; the full-size network's speed depends on it): `enc_depth` in
/// the encoder, self- and cross-attention of both decoders (`4 x dec_depth`) in the decoder.
/// Elsewhere (or with `POINTST3R_TRACT_MATMUL` / `POINTST3R_UNFUSED_ATTENTION` set) nothing is.
#[test]
fn every_attention_block_is_fused() {
    use pointst3r::runtime::kernels::sgemm::Isa;
    for name in [
        "pointst3r-small",
        "pointst3r-small-fp16",
        "pointst3r-small-int8",
    ] {
        let dir = root().join("models").join(name);
        let manifest: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("model.json")).unwrap())
                .unwrap();
        let depth = |k: &str| manifest["config"][k].as_u64().unwrap() as usize;
        let bundle = Bundle::open(&dir).unwrap();
        let net = Network::load(&bundle).unwrap();
        let kernels = net.kernels();
        let fused = |graph: &str| {
            kernels
                .iter()
                .find(|(g, _)| *g == graph)
                .map_or(0, |(_, k)| {
                    k.get("pointst3r.FusedAttention").copied().unwrap_or(0)
                })
        };
        let off = |v: &str| std::env::var_os(v).is_some_and(|v| v != "0");
        let on = !off("POINTST3R_TRACT_MATMUL") && !off("POINTST3R_UNFUSED_ATTENTION");
        let (enc, dec) = if Isa::detect() != Isa::Scalar && on {
            (depth("enc_depth"), 4 * depth("dec_depth"))
        } else {
            (0, 0)
        };
        assert_eq!(fused("encoder"), enc, "{name}: {kernels:?}");
        assert_eq!(fused("decoder"), dec, "{name}: {kernels:?}");
    }
}
