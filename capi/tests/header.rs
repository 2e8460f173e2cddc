//! The committed header is what cbindgen makes of the crate today.

use std::path::Path;

#[test]
fn committed_header_is_up_to_date() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(dir.join("cbindgen.toml")).expect("cbindgen.toml");
    let mut made = Vec::new();
    cbindgen::Builder::new()
        .with_crate(dir)
        .with_config(config)
        .generate()
        .expect("cbindgen runs on capi/src/lib.rs")
        .write(&mut made);
    let made = String::from_utf8(made).expect("UTF-8 header");
    let path = dir.join("include/pointst3r.h");
    if std::env::var_os("POINTST3R_BLESS").is_some() {
        std::fs::write(&path, &made).expect("write the header");
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == made,
        "{} is out of date: regenerate it with \
         `POINTST3R_BLESS=1 cargo test -p pointst3r-capi --test header` and commit it",
        path.display()
    );
}
