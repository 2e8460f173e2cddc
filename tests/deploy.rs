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

/// A release archive (`scripts/dist.sh`; named by `$POINTST3R_ARCHIVE`, run when set):
/// unpacked into an empty folder and started from another one with no `$POINTST3R_MODEL` and no
/// `$HOME`, its `bin/pointst3r` tracks the first frames of the clip as the source-tree one does.
/// `$POINTST3R_ARCHIVE_RUNNER` runs a foreign architecture's (`qemu-aarch64 -L
/// /usr/aarch64-linux-gnu`); its tracks are then compared within the tolerance of
/// `scripts/capi-aarch64.sh` (positions 1e-3 px, scores 1e-5, visibility equal).
#[cfg(unix)]
#[test]
fn a_release_archive_tracks_alone() {
    let Some(archive) = std::env::var_os("POINTST3R_ARCHIVE") else {
        eprintln!("not run: $POINTST3R_ARCHIVE names no archive (scripts/dist.sh makes one)");
        return;
    };
    let runner: Vec<String> = std::env::var("POINTST3R_ARCHIVE_RUNNER")
        .map(|r| r.split_whitespace().map(String::from).collect())
        .unwrap_or_default();
    let t = tempfile::tempdir().unwrap();
    let unpacked = t.path().join("unpacked");
    std::fs::create_dir(&unpacked).unwrap();
    let ok = Command::new("tar")
        .arg("-xzf")
        .arg(&archive)
        .arg("-C")
        .arg(&unpacked)
        .status()
        .unwrap();
    assert!(ok.success());
    let top: Vec<PathBuf> = std::fs::read_dir(&unpacked)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(top.len(), 1, "one top folder: {top:?}");
    let exe = top[0].join("bin/pointst3r");
    for f in [
        "README.md",
        "LICENSE",
        "THIRD-PARTY.txt",
        "include/pointst3r.h",
    ] {
        assert!(top[0].join(f).is_file(), "{f} missing from the archive");
    }
    let frames = t.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    let n = if runner.is_empty() { 6 } else { 2 };
    for k in 0..n {
        let name = format!("{k:05}.jpg");
        std::fs::copy(root().join("assets/clip").join(&name), frames.join(&name)).unwrap();
    }
    let elsewhere = t.path().join("work");
    std::fs::create_dir(&elsewhere).unwrap();
    let (a, b) = (t.path().join("archive.csv"), t.path().join("here.csv"));
    let args = |out: &Path| -> Vec<String> {
        [
            "track",
            "--frames",
            &frames.display().to_string(),
            "--queries",
            &root().join("assets/clip/queries.csv").display().to_string(),
            "--threads",
            "2",
            "--out",
            &out.display().to_string(),
        ]
        .map(String::from)
        .to_vec()
    };
    let mut cmd = match runner.split_first() {
        Some((r, rest)) => {
            let mut c = Command::new(r);
            c.args(rest).arg(&exe);
            c
        }
        None => Command::new(&exe),
    };
    let out = cmd
        .args(args(&a))
        .current_dir(&elsewhere)
        .env_remove("POINTST3R_MODEL")
        .env_remove("HOME")
        .env_remove("XDG_CACHE_HOME")
        .env("POINTST3R_INT8_KERNEL", "ours")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The default bundle the archive's executable used is its own: fp32 unless embedded.
    let embedded = top[0]
        .file_name()
        .unwrap()
        .to_string_lossy()
        .ends_with("-embedded");
    let model = root()
        .join(if embedded {
            "models/pointst3r-small-int8"
        } else {
            "models/pointst3r-small"
        })
        .display()
        .to_string();
    let mut here = args(&b);
    here.extend(["--model".to_string(), model]);
    let out = Command::new(env!("CARGO_BIN_EXE_pointst3r"))
        .args(&here)
        .env("POINTST3R_INT8_KERNEL", "ours")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (ta, tb) = (
        std::fs::read_to_string(&a).unwrap(),
        std::fs::read_to_string(&b).unwrap(),
    );
    if runner.is_empty() {
        assert_eq!(ta, tb);
        return;
    }
    let rows = |s: &str| -> Vec<Vec<f64>> {
        s.lines()
            .skip(1)
            .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
            .collect()
    };
    let (ra, rb) = (rows(&ta), rows(&tb));
    assert_eq!(ra.len(), rb.len());
    for (x, y) in ra.iter().zip(&rb) {
        assert_eq!(x[..2], y[..2]);
        assert!(
            (x[2] - y[2]).abs() < 1e-3 && (x[3] - y[3]).abs() < 1e-3,
            "{x:?} {y:?}"
        );
        assert_eq!(x[4], y[4], "{x:?} {y:?}");
        assert!((x[5] - y[5]).abs() < 1e-5, "{x:?} {y:?}");
    }
}
