//! A bundle compiled into the executable (`embed-model`, issue 27) loads and runs exactly as the
//! same bundle from its folder: the committed int8 bundle's files, held in memory as the
//! generated table holds them, give bit-identical descriptors and visibility on the bundled
//! clip; a changed byte or a missing file is refused by name. (`build.rs`'s table and the
//! executable's lookup are checked by `tests/deploy.rs` on an `embed-model` build.)

use std::path::{Path, PathBuf};

use pointst3r::runtime::bundle::Embedded;
use pointst3r::{Bundle, Network};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

/// `dir`'s model.json and listed files as an [`Embedded`] table (leaked: the table is
/// `'static` in a real build), with `edit` applied to the bytes first.
fn embed(dir: &Path, skip: Option<&str>, edit: impl Fn(&str, &mut Vec<u8>)) -> &'static Embedded {
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("model.json")).unwrap()).unwrap();
    let mut names = vec!["model.json".to_string()];
    names.extend(manifest["files"].as_object().unwrap().keys().cloned());
    let files: Vec<(&'static str, &'static [u8])> = names
        .into_iter()
        .filter(|n| Some(n.as_str()) != skip)
        .map(|n| {
            let mut bytes = std::fs::read(dir.join(&n)).unwrap();
            edit(&n, &mut bytes);
            let name: &'static str = Box::leak(n.into_boxed_str());
            let data: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            (name, data)
        })
        .collect();
    Box::leak(Box::new(Embedded {
        name: "pointst3r-small-int8",
        source: "tests/embedded.rs",
        files: Box::leak(files.into_boxed_slice()),
    }))
}

#[test]
fn embedded_bundle_runs_as_its_folder() {
    let dir = root().join("models/pointst3r-small-int8");
    let folder = Bundle::open(&dir).unwrap();
    let emb = Bundle::open_embedded(embed(&dir, None, |_, _| {})).unwrap();
    assert!(emb.embedded().is_some() && folder.embedded().is_none());
    assert_eq!(emb.manifest().name, folder.manifest().name);
    assert_eq!(
        emb.dir().display().to_string(),
        "<embedded pointst3r-small-int8>"
    );
    let a = Network::load(&folder).unwrap();
    let b = Network::load(&emb).unwrap();
    let f0 = image::open(root().join("assets/clip/00000.jpg"))
        .unwrap()
        .to_rgb8();
    let f1 = image::open(root().join("assets/clip/00003.jpg"))
        .unwrap()
        .to_rgb8();
    let run = |net: &Network| {
        let size = net.input_size();
        let r = |f: &image::RgbImage| {
            image::imageops::resize(f, size.0, size.1, image::imageops::FilterType::Triangle)
        };
        let x = net.encode(&r(&f0)).unwrap();
        let y = net.encode(&r(&f1)).unwrap();
        let o = net.decode(&x, &y).unwrap();
        (
            o.desc1().to_vec(),
            o.desc2().to_vec(),
            o.vis1().map(|v| v.to_vec()),
        )
    };
    let (ra, rb) = (run(&a), run(&b));
    assert!(!ra.0.is_empty());
    assert!(
        ra == rb,
        "the embedded bundle's outputs differ from its folder's"
    );
}

#[test]
fn a_changed_or_missing_embedded_file_is_refused_by_name() {
    let dir = root().join("models/pointst3r-small-int8");
    let flipped = embed(&dir, None, |n, b| {
        if n == "decoder.onnx.data" {
            b[1000] ^= 1;
        }
    });
    let e = Bundle::open_embedded(flipped).unwrap_err().to_string();
    assert!(
        e.contains("<embedded pointst3r-small-int8>/decoder.onnx.data") && e.contains("SHA-256"),
        "{e}"
    );
    let missing = embed(&dir, Some("encoder.onnx.data"), |_, _| {});
    let e = Bundle::open_embedded(missing).unwrap_err().to_string();
    assert!(
        e.contains("encoder.onnx.data") && e.contains("not compiled in"),
        "{e}"
    );
    let truncated = embed(&dir, None, |n, b| {
        if n == "encoder.onnx" {
            b.truncate(b.len() - 1);
        }
    });
    let e = Bundle::open_embedded(truncated).unwrap_err().to_string();
    assert!(e.contains("encoder.onnx") && e.contains("bytes"), "{e}");
}
