//! Stable-Rust stand-ins for fuzz targets over what a device feeds the tracker: random byte
//! flips, insertions, deletions and truncations of real inputs (JPEG frames of every layout,
//! the query CSV, a bundle's model.json and ONNX graph), which must give errors or results,
//! never panics or aborts. `MUTATIONS=<n>` per input (default 150).

use std::path::Path;

use pointst3r::{Bundle, Network};

fn rng(s: &mut u64) -> u64 {
    *s ^= *s << 13;
    *s ^= *s >> 7;
    *s ^= *s << 17;
    *s
}

fn mutate(orig: &[u8], seed: &mut u64) -> Vec<u8> {
    let mut b = orig.to_vec();
    for _ in 0..1 + rng(seed) % 4 {
        let pos = (rng(seed) as usize) % b.len().max(1);
        match rng(seed) % 5 {
            0 => b.truncate(pos),
            1 => b.insert(pos.min(b.len()), rng(seed) as u8),
            2 if !b.is_empty() => {
                b.remove(pos.min(b.len() - 1));
            }
            _ if !b.is_empty() => {
                let p = pos.min(b.len() - 1);
                b[p] ^= 1 << (rng(seed) % 8);
            }
            _ => {}
        }
    }
    b
}

fn iters(default: usize) -> usize {
    std::env::var("MUTATIONS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn mutated_jpegs_never_panic() {
    let dir = root().join("tests/fixtures/jpeg");
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let (mut ok, mut err) = (0, 0);
    for name in [
        "clip_420",
        "synth_progressive",
        "synth_gray",
        "clip_cmyk",
        "synth_restart",
        "clip_440_cv2",
    ] {
        let orig = std::fs::read(dir.join(format!("{name}.jpg"))).unwrap();
        for _ in 0..iters(150) {
            match pointst3r::io::imageio::decode_rgb(&mutate(&orig, &mut seed)) {
                Ok(img) => {
                    assert!(img.width() > 0 && img.height() > 0);
                    ok += 1
                }
                Err(e) => {
                    assert!(!e.is_empty());
                    err += 1
                }
            }
        }
    }
    eprintln!("mutated JPEGs: {ok} decoded, {err} refused");
    assert!(err > 0);
}

#[test]
fn mutated_query_files_never_panic() {
    let orig = std::fs::read(root().join("assets/clip/queries.csv")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("q.csv");
    let mut seed = 0x9e37_79b9_7f4a_7c15u64;
    for _ in 0..iters(150) * 4 {
        std::fs::write(&p, mutate(&orig, &mut seed)).unwrap();
        if let Ok(q) = pointst3r::io::tracks::read_queries(&p, (512, 384)) {
            assert!(q
                .iter()
                .all(|q| (0.0..=512.0).contains(&q.x) && (0.0..=384.0).contains(&q.y)));
        }
    }
}

/// Rewrites `name`'s checksum and size in `d`'s model.json, so that a mutated graph gets past
/// the checksums to the ONNX reader and tract.
fn relist(d: &Path, name: &str) {
    let mpath = d.join("model.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
    let p = d.join(name);
    m["files"][name]["sha256"] = pointst3r::runtime::bundle::sha256_file(&p).unwrap().into();
    m["files"][name]["bytes"] = std::fs::metadata(&p).unwrap().len().into();
    std::fs::write(&mpath, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

#[test]
fn mutated_bundles_never_panic() {
    let src = root().join("models/golden/tiny");
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().join("b");
    std::fs::create_dir(&d).unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), d.join(e.file_name())).unwrap();
    }
    let manifest = std::fs::read(d.join("model.json")).unwrap();
    let mut seed = 0xd1b5_4a32_d192_ed03u64;
    // model.json: parsed and validated, never trusted.
    for _ in 0..iters(150) * 2 {
        std::fs::write(d.join("model.json"), mutate(&manifest, &mut seed)).unwrap();
        if let Ok(b) = Bundle::open(&d) {
            let _ = Network::load(&b);
        }
    }
    std::fs::write(d.join("model.json"), &manifest).unwrap();
    // The encoder graph (protobuf), with model.json listing the mutated file: the external-data
    // check, then tract's parser and our passes.
    let graph = std::fs::read(d.join("encoder.onnx")).unwrap();
    let (mut opened, mut loaded) = (0, 0);
    for _ in 0..iters(150) / 5 {
        std::fs::write(d.join("encoder.onnx"), mutate(&graph, &mut seed)).unwrap();
        relist(&d, "encoder.onnx");
        if let Ok(b) = Bundle::open(&d) {
            opened += 1;
            loaded += usize::from(Network::load(&b).is_ok());
        }
    }
    eprintln!("mutated encoder graphs: {opened} opened, {loaded} loaded");
}
