//! Interrupted runs: a `synth` killed mid-write leaves no folder that looks complete (no
//! `dataset.json`, which is written last), the readers refuse it, and a second run says what it
//! found; a quantize folder without model.json is recognised the same way. Outputs are written
//! atomically (`io::write_atomic*`, unit-tested in `src/io/atomic.rs`).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_pointst3r")
}

fn has_video_folder(out: &Path) -> bool {
    std::fs::read_dir(out).is_ok_and(|rd| {
        rd.filter_map(|e| e.ok())
            .any(|e| e.file_name().to_string_lossy().starts_with("synth_"))
    })
}

#[test]
fn a_killed_synth_leaves_no_complete_looking_dataset() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("val");
    // The val preset (30 videos x 48 frames) takes far longer than the moment we kill it at.
    let mut child = Command::new(bin())
        .args(["synth", "--preset", "val", "--out"])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while !has_video_folder(&out) {
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "synth wrote nothing"
        );
        assert!(child.try_wait().unwrap().is_none(), "synth ended early");
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(Duration::from_millis(300));
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!out.join("dataset.json").exists());
    let e = pointst3r::data::open(&out, pointst3r::data::Format::Auto)
        .err()
        .expect("an interrupted synth must not open as a dataset")
        .to_string();
    assert!(e.contains("val"), "{e}");
    let again = Command::new(bin())
        .args(["synth", "--preset", "val", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!again.status.success());
    let msg = String::from_utf8_lossy(&again.stderr);
    assert!(
        msg.contains("no dataset.json") && msg.contains("interrupted synth"),
        "{msg}"
    );
}

#[test]
fn an_interrupted_quantize_folder_is_recognised() {
    use pointst3r_quantize::{quantize_bundle, BundleOptions, Precision};
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("q");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("encoder.onnx"), b"half a graph").unwrap();
    let opts = BundleOptions {
        precision: Precision::Fp16,
        keep_float: vec![],
        keep_exact: false,
        per_token: true,
        calibration: None,
        name: None,
    };
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let e = quantize_bundle(&root.join("models/golden/tiny"), &out, &opts)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no model.json") && e.contains("interrupted"),
        "{e}"
    );
    // What was there is kept.
    assert_eq!(
        std::fs::read(out.join("encoder.onnx")).unwrap(),
        b"half a graph"
    );
}
