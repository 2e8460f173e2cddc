//! `cargo +nightly fuzz run bundle fuzz/seeds/bundle`: the bundle loader on a copy of the tiny
//! golden bundle with one file replaced by the input. First byte even: the input is model.json
//! (parsed and validated, never trusted); odd: it is encoder.onnx, listed in model.json with
//! its real size and checksum so that it reaches the external-data checks, tract's ONNX reader
//! and our graph passes. Must return errors, never panic.
#![no_main]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use pointst3r::runtime::bundle::sha256_file;
use pointst3r::{Bundle, Network};

fn bundle_dir() -> &'static (PathBuf, Vec<u8>) {
    static DIR: OnceLock<(PathBuf, Vec<u8>)> = OnceLock::new();
    DIR.get_or_init(|| {
        let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/golden/tiny");
        let d = std::env::temp_dir().join(format!("pointst3r-fuzz-bundle-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("temp dir");
        for e in std::fs::read_dir(&src).expect("models/golden/tiny") {
            let e = e.expect("entry");
            std::fs::copy(e.path(), d.join(e.file_name())).expect("copy");
        }
        let manifest = std::fs::read(d.join("model.json")).expect("model.json");
        (d, manifest)
    })
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else {
        return;
    };
    let (d, manifest) = bundle_dir();
    if mode % 2 == 0 {
        std::fs::write(d.join("model.json"), rest).expect("write");
    } else {
        let graph = d.join("encoder.onnx");
        std::fs::write(&graph, rest).expect("write");
        let mut m: serde_json::Value = serde_json::from_slice(manifest).expect("golden manifest");
        m["files"]["encoder.onnx"]["sha256"] = sha256_file(&graph).expect("hash").into();
        m["files"]["encoder.onnx"]["bytes"] = (rest.len() as u64).into();
        std::fs::write(d.join("model.json"), m.to_string()).expect("write");
    }
    if let Ok(b) = Bundle::open(d) {
        let _ = Network::load(&b);
    }
});
