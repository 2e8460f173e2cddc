//! The C example (`capi/examples/track.c`), built with the system C compiler against the static
//! library, tracks the bundled clip exactly as the command-line tool does.

use std::path::{Path, PathBuf};
use std::process::Command;

/// `target/<profile>`, where cargo puts the static library and the `pointst3r` binary.
fn target_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>")
        .to_path_buf()
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The libraries the static library needs (`cargo rustc -- --print native-static-libs`).
pub const NATIVE_LIBS: [&str; 6] = ["-lgcc_s", "-lutil", "-lrt", "-lpthread", "-lm", "-ldl"];

/// (query, t) -> (x, y, visible, score) of a tracks CSV.
fn read_csv(p: &Path) -> Vec<(usize, usize, f32, f32, u8, f32)> {
    let text = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("query,t,x,y,visible,score"),
        "{}",
        p.display()
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 6, "{l}");
            (
                f[0].parse().unwrap(),
                f[1].parse().unwrap(),
                f[2].parse().unwrap(),
                f[3].parse().unwrap(),
                f[4].parse().unwrap(),
                f[5].parse().unwrap(),
            )
        })
        .collect()
}

#[test]
fn c_example_tracks_like_the_cli() {
    let target = target_dir();
    // A test build leaves the library in deps/; `cargo build` also copies it up.
    let lib = ["deps/libpointst3r_c.a", "libpointst3r_c.a"]
        .iter()
        .map(|p| target.join(p))
        .find(|p| p.is_file())
        .unwrap_or_else(|| panic!("libpointst3r_c.a was not built in {}", target.display()));
    let cli = target.join("pointst3r");
    assert!(
        cli.is_file(),
        "{} is missing: this test compares with the command-line tool; run the workspace's \
         test command (`cargo test --workspace`), which builds it",
        cli.display()
    );
    let tmp = tempfile::tempdir().unwrap();
    let exe = tmp.path().join("track");
    let root = root();
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let out = Command::new(&cc)
        .args([
            "-O2",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-std=c11",
            "-D_DEFAULT_SOURCE",
        ])
        .arg("-I")
        .arg(root.join("capi/include"))
        .arg(root.join("capi/examples/track.c"))
        .arg(&lib)
        .args(NATIVE_LIBS)
        .arg("-Wl,-z,noexecstack")
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| panic!("running {cc}: {e}"));
    assert!(
        out.status.success(),
        "{cc} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The first 6 frames of the bundled clip (the whole clip takes minutes in a debug build).
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for t in 0..6 {
        let name = format!("{t:05}.jpg");
        std::fs::copy(root.join("assets/clip").join(&name), frames.join(&name)).unwrap();
    }
    let queries = root.join("assets/clip/queries.csv");
    let (c_csv, cli_csv) = (tmp.path().join("c.csv"), tmp.path().join("cli.csv"));
    let run = Command::new(&exe)
        .args(["--threads", "2"])
        .arg(&frames)
        .arg(&queries)
        .arg(&c_csv)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "the C example failed:\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("frame 5: query 0 at"), "{stderr}");
    // The C example tracks with pt3_tracker_new: the library's default, the paper's argmax
    // (the CLI's default is the Viterbi path).
    let run = Command::new(&cli)
        .args(["track", "--threads", "2", "--decode", "argmax", "--frames"])
        .arg(&frames)
        .arg("--queries")
        .arg(&queries)
        .arg("--out")
        .arg(&cli_csv)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "pointst3r track failed:\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let (c, cli) = (read_csv(&c_csv), read_csv(&cli_csv));
    assert_eq!(c.len(), 12 * 6);
    assert_eq!(c, cli, "the C example's tracks differ from the CLI's");
    // The tracks move: a test of a tracker that did nothing would fail here.
    assert!(c.iter().any(|r| r.1 > 0 && r.5 < 1.0));

    // Bad input through the C API: a missing model folder is an error message, not a crash.
    let run = Command::new(&exe)
        .args(["--model", "/nonexistent/bundle"])
        .arg(&frames)
        .arg(&queries)
        .arg(tmp.path().join("x.csv"))
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(1));
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(
        stderr.contains("pt3_model_open failed (status 3)")
            && stderr.contains("/nonexistent/bundle"),
        "{stderr}"
    );
}

/// The shared library, copied into a prefix's `lib/` (as the release archive has it), looks for
/// the default bundle in that prefix's `share/pointst3r/models` first: a corrupt bundle there is
/// the error (named by its path), a good one is used, from any working directory.
#[cfg(target_os = "linux")]
#[test]
fn shared_library_finds_the_bundle_beside_it() {
    let target = target_dir();
    let so = ["deps/libpointst3r_c.so", "libpointst3r_c.so"]
        .iter()
        .map(|p| target.join(p))
        .find(|p| p.is_file())
        .unwrap_or_else(|| panic!("libpointst3r_c.so was not built in {}", target.display()));
    let tmp = tempfile::tempdir().unwrap();
    let prefix = tmp.path().join("prefix");
    let lib = prefix.join("lib");
    std::fs::create_dir_all(&lib).unwrap();
    std::fs::copy(&so, lib.join("libpointst3r_c.so")).unwrap();
    let root = root();
    let exe = tmp.path().join("track");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let out = Command::new(&cc)
        .args(["-O2", "-std=c11", "-D_DEFAULT_SOURCE", "-I"])
        .arg(root.join("capi/include"))
        .arg(root.join("capi/examples/track.c"))
        .arg(format!("-L{}", lib.display()))
        .arg("-lpointst3r_c")
        .arg(format!("-Wl,-rpath,{}", lib.display()))
        .arg("-o")
        .arg(&exe)
        .output()
        .unwrap_or_else(|e| panic!("running {cc}: {e}"));
    assert!(
        out.status.success(),
        "{cc} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for t in 0..2 {
        let name = format!("{t:05}.jpg");
        std::fs::copy(root.join("assets/clip").join(&name), frames.join(&name)).unwrap();
    }
    let queries = root.join("assets/clip/queries.csv");
    let models = prefix.join("share/pointst3r/models");
    let bundle = models.join("pointst3r-small");
    std::fs::create_dir_all(&bundle).unwrap();
    std::fs::write(bundle.join("model.json"), "{").unwrap();
    let elsewhere = tmp.path().join("work");
    std::fs::create_dir(&elsewhere).unwrap();
    let track = || {
        Command::new(&exe)
            .arg(&frames)
            .arg(&queries)
            .arg(elsewhere.join("out.csv"))
            .current_dir(&elsewhere)
            .env_remove("POINTST3R_MODEL")
            // cargo points the loader at target/<profile>/deps, ahead of the rpath
            .env_remove("LD_LIBRARY_PATH")
            .output()
            .unwrap()
    };
    let run = track();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&bundle.join("model.json").display().to_string()),
        "{stderr}"
    );
    std::fs::remove_dir_all(&bundle).unwrap();
    std::os::unix::fs::symlink(root.join("models/pointst3r-small"), &bundle).unwrap();
    let run = track();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
}
