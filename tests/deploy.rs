//! The executable copied away from the source tree finds its default model beside itself
//! (`<exe dir>/models/...`) or in its installation prefix (`<prefix>/share/pointst3r/models`),
//! ahead of the source tree, from any working directory; and it tracks there as it does here.
//! (The search order and its error are unit-tested in `src/runtime/bundle.rs`.)

use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Puts the built executable at `dir/pointst3r`: a hard link where the file system allows
/// (the process sees the path it was started by; no 60 MB copy per test), else a copy.
fn install(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let exe = dir.join("pointst3r");
    let built = env!("CARGO_BIN_EXE_pointst3r");
    if std::fs::hard_link(built, &exe).is_err() {
        std::fs::copy(built, &exe).unwrap();
    }
    exe
}

#[cfg(unix)]
fn link(target: &Path, at: &Path) {
    std::fs::create_dir_all(at.parent().unwrap()).unwrap();
    std::os::unix::fs::symlink(target, at).unwrap();
}

fn run(exe: &Path, cwd: &Path, args: &[&str]) -> (bool, String) {
    let out = Command::new(exe)
        .args(args)
        .current_dir(cwd)
        .env_remove("POINTST3R_MODEL")
        .output()
        .unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

#[cfg(unix)]
#[test]
fn a_copied_executable_finds_the_model_beside_it() {
    let t = tempfile::tempdir().unwrap();
    let elsewhere = t.path().join("work");
    std::fs::create_dir_all(&elsewhere).unwrap();
    // Beside the executable: `models/pointst3r-small` here is the fp16 bundle, so the name
    // `info` prints shows which one was found (the source tree's fp32 one comes later).
    let bin = t.path().join("bin");
    let exe = install(&bin);
    link(
        &root().join("models/pointst3r-small-fp16"),
        &bin.join("models/pointst3r-small"),
    );
    let (ok, text) = run(&exe, &elsewhere, &["info"]);
    assert!(ok, "{text}");
    assert!(text.contains("pointst3r-small-fp16"), "{text}");
    assert!(
        text.contains(&bin.join("models").display().to_string()),
        "{text}"
    );
    // In an installation prefix: <prefix>/bin/pointst3r, <prefix>/share/pointst3r/models.
    let prefix = t.path().join("prefix");
    let exe2 = install(&prefix.join("bin"));
    link(
        &root().join("models/pointst3r-small-int8"),
        &prefix.join("share/pointst3r/models/pointst3r-small"),
    );
    let (ok, text) = run(&exe2, &elsewhere, &["info"]);
    assert!(ok, "{text}");
    assert!(text.contains("pointst3r-small-int8"), "{text}");
}

#[cfg(unix)]
#[test]
fn a_copied_executable_tracks_as_the_source_tree_one() {
    let t = tempfile::tempdir().unwrap();
    let bin = t.path().join("bin");
    let exe = install(&bin);
    link(
        &root().join("models/pointst3r-small"),
        &bin.join("models/pointst3r-small"),
    );
    let frames = root().join("assets/clip");
    let (a, b) = (t.path().join("copied.csv"), t.path().join("here.csv"));
    let elsewhere = t.path().to_path_buf();
    let f = frames.display().to_string();
    let (ok, text) = run(
        &exe,
        &elsewhere,
        &[
            "track",
            "--frames",
            &f,
            "--grid",
            "3",
            "--threads",
            "1",
            "--out",
            &a.display().to_string(),
        ],
    );
    assert!(ok, "{text}");
    let model = root().join("models/pointst3r-small").display().to_string();
    let (ok, text) = run(
        Path::new(env!("CARGO_BIN_EXE_pointst3r")),
        &root(),
        &[
            "track",
            "--frames",
            &f,
            "--grid",
            "3",
            "--threads",
            "1",
            "--model",
            &model,
            "--out",
            &b.display().to_string(),
        ],
    );
    assert!(ok, "{text}");
    assert_eq!(
        std::fs::read_to_string(&a).unwrap(),
        std::fs::read_to_string(&b).unwrap()
    );
}

/// The `embed-model` build (`scripts/test.sh` builds it and names it in
/// `$POINTST3R_EMBEDDED_EXE`): alone in an empty folder, started from another one with no
/// `$POINTST3R_MODEL` and no `$HOME`, it finds the bundle compiled into it and tracks the clip
/// as the source-tree executable does with the same bundle's folder.
#[cfg(unix)]
#[test]
fn an_embedded_executable_needs_nothing_beside_it() {
    let Some(built) = std::env::var_os("POINTST3R_EMBEDDED_EXE") else {
        eprintln!(
            "not run: $POINTST3R_EMBEDDED_EXE names no `--features embed-model` build \
             (scripts/test.sh builds one and sets it)"
        );
        return;
    };
    let t = tempfile::tempdir().unwrap();
    let bin = t.path().join("alone");
    std::fs::create_dir_all(&bin).unwrap();
    let exe = bin.join("pointst3r");
    if std::fs::hard_link(&built, &exe).is_err() {
        std::fs::copy(&built, &exe).unwrap();
    }
    let elsewhere = t.path().join("work");
    std::fs::create_dir_all(&elsewhere).unwrap();
    // The int8 kernels are chosen by timing at load unless forced; both runs force the same.
    let run_alone = |exe: &Path, cwd: &Path, args: &[&str]| {
        let out = Command::new(exe)
            .args(args)
            .current_dir(cwd)
            .env_remove("POINTST3R_MODEL")
            .env_remove("HOME")
            .env_remove("XDG_CACHE_HOME")
            .env("POINTST3R_INT8_KERNEL", "ours")
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        (out.status.success(), text)
    };
    let (ok, text) = run_alone(&exe, &elsewhere, &["info"]);
    assert!(ok, "{text}");
    assert!(
        text.contains("<embedded pointst3r-small-int8>")
            && text.contains("compiled into the executable"),
        "{text}"
    );
    let f = root().join("assets/clip").display().to_string();
    let (a, b) = (t.path().join("alone.csv"), t.path().join("here.csv"));
    let args = |out: &Path| {
        vec![
            "track".to_string(),
            "--frames".into(),
            f.clone(),
            "--grid".into(),
            "3".into(),
            "--threads".into(),
            "1".into(),
            "--out".into(),
            out.display().to_string(),
        ]
    };
    let a_args = args(&a);
    let a_refs: Vec<&str> = a_args.iter().map(String::as_str).collect();
    let (ok, text) = run_alone(&exe, &elsewhere, &a_refs);
    assert!(ok, "{text}");
    let model = root()
        .join("models/pointst3r-small-int8")
        .display()
        .to_string();
    let mut b_args = args(&b);
    b_args.extend(["--model".to_string(), model]);
    let b_refs: Vec<&str> = b_args.iter().map(String::as_str).collect();
    let (ok, text) = run_alone(Path::new(env!("CARGO_BIN_EXE_pointst3r")), &root(), &b_refs);
    assert!(ok, "{text}");
    assert_eq!(
        std::fs::read_to_string(&a).unwrap(),
        std::fs::read_to_string(&b).unwrap()
    );
}
