//! The command line's decoding defaults (issue 25): `track` and `eval` decode with the Viterbi
//! path unless `--decode argmax`; `--protocol pointst3r` always takes the paper's argmax; the
//! flags that need the other decoder are refused by name, with nothing written.

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn run(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_pointst3r"))
        .args(args)
        .current_dir(root())
        .env_remove("POINTST3R_MODEL")
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

/// `track` on the committed clip (6 frames), a 4 x 4 grid, one thread, the extra flags.
fn track(out: &Path, extra: &[&str]) -> (bool, String) {
    let clip = root().join("assets/clip").display().to_string();
    let o = out.display().to_string();
    let mut args = vec![
        "track",
        "--frames",
        &clip,
        "--grid",
        "4",
        "--threads",
        "1",
        "--out",
        &o,
    ];
    args.extend_from_slice(extra);
    run(&args)
}

#[test]
fn track_decodes_with_viterbi_by_default_and_argmax_is_a_flag_away() {
    let t = tempfile::tempdir().unwrap();
    let (d, v, a) = (
        t.path().join("default.csv"),
        t.path().join("viterbi.csv"),
        t.path().join("argmax.csv"),
    );
    let (ok, text) = track(&d, &[]);
    assert!(ok, "{text}");
    // A clip this short fits the offline path: no lag was chosen for it.
    assert!(!text.contains("--lag"), "{text}");
    let (ok, text) = track(&v, &["--decode", "viterbi"]);
    assert!(ok, "{text}");
    let (ok, text) = track(&a, &["--decode", "argmax"]);
    assert!(ok, "{text}");
    let read = |p: &Path| std::fs::read_to_string(p).unwrap();
    assert_eq!(
        read(&d),
        read(&v),
        "the default is the offline Viterbi path"
    );
    assert_ne!(
        read(&d),
        read(&a),
        "the argmax tracks differ from the path's"
    );
    // A lag is the Viterbi decoder's: refused with the argmax, nothing written.
    let bad = t.path().join("bad.csv");
    let (ok, text) = track(&bad, &["--decode", "argmax", "--lag", "2"]);
    assert!(
        !ok && text.contains("--lag") && text.contains("argmax"),
        "{text}"
    );
    assert!(!bad.exists());
    // A lag without --decode: the Viterbi decoder, streaming.
    let (ok, text) = track(&bad, &["--lag", "2"]);
    assert!(ok, "{text}");
}

#[test]
fn viterbi_stay_is_a_flag_with_a_value() {
    let t = tempfile::tempdir().unwrap();
    let (d, off, on) = (
        t.path().join("default.csv"),
        t.path().join("off.csv"),
        t.path().join("on.csv"),
    );
    for (out, extra) in [
        (&d, &[][..]),
        (&off, &["--viterbi-stay", "false"][..]),
        (&on, &["--viterbi-stay", "true"][..]),
    ] {
        let (ok, text) = track(out, extra);
        assert!(ok, "{text}");
    }
    let read = |p: &Path| std::fs::read_to_string(p).unwrap();
    assert_eq!(read(&d), read(&on), "on is the default");
    let bad = t.path().join("bad.csv");
    let (ok, text) = track(&bad, &["--viterbi-stay", "maybe"]);
    assert!(!ok && text.contains("--viterbi-stay"), "{text}");
    assert!(!bad.exists());
}

#[test]
fn the_papers_protocol_decodes_with_the_argmax() {
    let t = tempfile::tempdir().unwrap();
    let ds = root()
        .join("tests/fixtures/np2/tapvid/davis_p5.pkl")
        .display()
        .to_string();
    let j = t.path().join("paper.json");
    let (ok, text) = run(&[
        "eval",
        "--dataset",
        &ds,
        "--protocol",
        "pointst3r",
        "--threads",
        "2",
        "--json",
        &j.display().to_string(),
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("decoding: argmax"), "{text}");
    for extra in [&["--decode", "viterbi"][..], &["--lag", "4"][..]] {
        let j2 = t.path().join("refused.json");
        let mut args = vec![
            "eval",
            "--dataset",
            &ds,
            "--protocol",
            "pointst3r",
            "--json",
            j2.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        let (ok, text) = run(&args);
        assert!(
            !ok && text.contains("--protocol pointst3r decodes with the paper's argmax"),
            "{text}"
        );
        assert!(!j2.exists());
    }
}
