//! With the `embed-model` feature, writes `$OUT_DIR/embedded.rs`: every file of one model
//! bundle (`model.json` and the files it lists) as `include_bytes!`, so that the executable is
//! the whole deployment (issue 27). The bundle is `$POINTST3R_EMBED_BUNDLE` (a folder), by
//! default the committed int8 one. Without the feature nothing is generated.

use std::path::{Path, PathBuf};

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=POINTST3R_EMBED_BUNDLE");
    if std::env::var_os("CARGO_FEATURE_EMBED_MODEL").is_none() {
        return;
    }
    let root = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("set by cargo"));
    let dir = std::env::var_os("POINTST3R_EMBED_BUNDLE")
        .map(PathBuf::from)
        .unwrap_or_else(|| root.join("models/pointst3r-small-int8"));
    let dir = if dir.is_absolute() {
        dir
    } else {
        root.join(dir)
    };
    let manifest = dir.join("model.json");
    let text = std::fs::read_to_string(&manifest).unwrap_or_else(|e| {
        panic!(
            "embed-model: cannot read {} ({e}); set POINTST3R_EMBED_BUNDLE to a bundle folder",
            manifest.display()
        )
    });
    let json: serde_json::Value = serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("embed-model: {}: not JSON ({e})", manifest.display()));
    let files = json["files"].as_object().unwrap_or_else(|| {
        panic!(
            "embed-model: {}: no `files` object (not a bundle's model.json)",
            manifest.display()
        )
    });
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "embedded".into());
    let entry = |file: &str| -> String {
        let p: &Path = &dir.join(file);
        assert!(
            p.is_file(),
            "embed-model: {} (listed in {}) is missing",
            p.display(),
            manifest.display()
        );
        println!("cargo:rerun-if-changed={}", p.display());
        format!(
            "    ({file:?}, include_bytes!({:?})),\n",
            p.display().to_string()
        )
    };
    let mut out = String::from(
        "/// The bundle compiled into this executable (`embed-model` feature).\n\
         pub static EMBEDDED: crate::runtime::bundle::Embedded = crate::runtime::bundle::Embedded {\n",
    );
    out += &format!(
        "  name: {name:?},\n  source: {:?},\n  files: &[\n",
        dir.display().to_string()
    );
    out += &entry("model.json");
    for file in files.keys() {
        out += &entry(file);
    }
    out += "  ],\n};\n";
    let dest =
        PathBuf::from(std::env::var_os("OUT_DIR").expect("set by cargo")).join("embedded.rs");
    std::fs::write(&dest, out).expect("write embedded.rs");
}
