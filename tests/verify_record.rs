//! Opening an unchanged bundle again skips the checksums it verified before
//! (`src/runtime/verified.rs`); any write to a file brings its hashing back, and a corrupted
//! file is still caught. One test in its own binary: it sets the record's location.

use std::path::Path;

use pointst3r::runtime::verified::files_hashed;
use pointst3r::runtime::Bundle;

#[test]
fn verified_files_are_not_hashed_again_until_they_change() {
    let tmp = tempfile::tempdir().unwrap();
    std::env::set_var("POINTST3R_VERIFY_CACHE", tmp.path().join("verified.json"));
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/golden/tiny");
    let d = tmp.path().join("tiny");
    std::fs::create_dir(&d).unwrap();
    for e in std::fs::read_dir(&src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), d.join(e.file_name())).unwrap();
    }
    let files = 6;
    // Fresh copies are younger than the racy window: hashed every time, not recorded.
    let h0 = files_hashed();
    Bundle::open(&d).unwrap();
    Bundle::open(&d).unwrap();
    assert_eq!(files_hashed() - h0, 2 * files);
    assert!(!tmp.path().join("verified.json").exists());
    std::thread::sleep(std::time::Duration::from_secs(
        pointst3r::runtime::verified::RACY_SECS + 1,
    ));
    let h1 = files_hashed();
    Bundle::open(&d).unwrap(); // verified and recorded
    assert_eq!(files_hashed() - h1, files);
    let h2 = files_hashed();
    Bundle::open(&d).unwrap(); // nothing hashed
    assert_eq!(files_hashed() - h2, 0);
    // A flipped byte (same size) changes the file's status-change time: hashed, and caught.
    let data = d.join("decoder.onnx.data");
    let mut bytes = std::fs::read(&data).unwrap();
    bytes[100] ^= 0xff;
    std::fs::write(&data, &bytes).unwrap();
    let h3 = files_hashed();
    let e = Bundle::open(&d).unwrap_err().to_string();
    assert!(
        e.contains("decoder.onnx.data") && e.contains("SHA-256"),
        "{e}"
    );
    assert_eq!(files_hashed() - h3, 1);
    // Fixed again: hashed (and, being fresh, not recorded yet).
    bytes[100] ^= 0xff;
    std::fs::write(&data, &bytes).unwrap();
    let h4 = files_hashed();
    Bundle::open(&d).unwrap();
    assert_eq!(files_hashed() - h4, 1);
    // A corrupt record is ignored.
    std::fs::write(tmp.path().join("verified.json"), "{not json").unwrap();
    let h5 = files_hashed();
    Bundle::open(&d).unwrap();
    assert_eq!(files_hashed() - h5, files);
}
