//! The dataset readers against fixtures written by the real libraries (pickle, numpy 1 and 2,
//! Pillow): see tests/fixtures/make_fixtures.py, whose closed formulas these tests recompute.

use std::path::{Path, PathBuf};

use pointst3r::data::{self, egopoints, Dataset, Format, Frames, PointsFrame, Video};
use pointst3r::Error;

const W: u32 = 16;
const H: u32 = 12;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn numpys() -> [PathBuf; 2] {
    [fixtures().join("np1"), fixtures().join("np2")]
}

fn px(n: usize, t: usize, s: usize) -> (f64, f64) {
    (
        1.5 + 3.0 * n as f64 + 0.25 * t as f64 + s as f64,
        2.0 + 2.0 * n as f64 + 0.5 * t as f64 + s as f64,
    )
}

fn occ(n: usize, t: usize) -> bool {
    matches!((n + t) % 3, 0)
}

fn frame_color(t: usize, s: usize) -> [i32; 3] {
    [
        (t as i32 * 60) % 256,
        100 + s as i32 * 20,
        200 - t as i32 * 40,
    ]
}

fn check_tracks(v: &Video, nt: (usize, usize), s: usize, nan_occluded: bool) {
    let (n, t) = nt;
    assert_eq!(v.tracks.shape(), [n, t, 2], "{}", v.name);
    assert_eq!(v.occluded.shape(), [n, t]);
    for i in 0..n {
        for j in 0..t {
            assert_eq!(
                v.occluded[[i, j]],
                occ(i, j),
                "{} occluded[{i},{j}]",
                v.name
            );
            let (x, y) = px(i, j, s);
            let (gx, gy) = (v.tracks[[i, j, 0]], v.tracks[[i, j, 1]]);
            if nan_occluded && occ(i, j) {
                assert!(gx.is_nan() && gy.is_nan());
                continue;
            }
            assert!(
                (f64::from(gx) - x).abs() < 1e-4 && (f64::from(gy) - y).abs() < 1e-4,
                "{} track {i} frame {j}: ({gx}, {gy}) != ({x}, {y})",
                v.name
            );
        }
    }
}

fn check_raw_frames(v: &Video, path: &Path, t: usize, s: usize) {
    assert!(matches!(v.frames, Frames::Raw { .. }));
    assert_eq!(v.frames.len(), t);
    assert_eq!(v.frames.size(), (W, H));
    for f in 0..t {
        let img = v.frames.get(f, path).unwrap();
        for i in 0..H as usize {
            for j in 0..W as usize {
                let p = img.get_pixel(j as u32, i as u32).0;
                for (c, &got) in p.iter().enumerate() {
                    let want = (f * 40 + i * 7 + j * 3 + c * 50 + s * 5) % 256;
                    assert_eq!(got as usize, want, "frame {f} pixel ({i},{j}) channel {c}");
                }
            }
        }
    }
}

fn check_jpeg_frames(v: &Video, path: &Path, t: usize, s: usize) {
    assert_eq!(v.frames.len(), t);
    assert_eq!(v.frames.size(), (W, H));
    for f in 0..t {
        let img = v.frames.get(f, path).unwrap();
        let p = img.get_pixel(5, 5).0;
        let want = frame_color(f, s);
        for c in 0..3 {
            assert!(
                (i32::from(p[c]) - want[c]).abs() <= 6,
                "frame {f} channel {c}: {} vs {}",
                p[c],
                want[c]
            );
        }
    }
}

fn open(path: &Path, f: Format) -> Box<dyn Dataset> {
    data::open(path, f).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn err_of(r: pointst3r::Result<Video>) -> Error {
    match r {
        Ok(v) => panic!("expected an error, got video {}", v.name),
        Err(e) => e,
    }
}

#[test]
fn davis_dict_every_protocol_and_numpy() {
    for np in numpys() {
        for proto in 2..=5 {
            let p = np.join(format!("tapvid/davis_p{proto}.pkl"));
            assert_eq!(
                data::detect(&p).unwrap(),
                Format::TapvidPickle,
                "{}",
                p.display()
            );
            for fmt in [Format::Auto, Format::TapvidPickle] {
                let ds = open(&p, fmt);
                assert_eq!(ds.format(), Format::TapvidPickle);
                assert_eq!(ds.len(), 2);
                assert_eq!((ds.name(0), ds.name(1)), ("bear", "car"));
                let v = ds.video(0).unwrap();
                assert_eq!(v.name, "bear");
                check_tracks(&v, (4, 3), 0, false);
                check_raw_frames(&v, &p, 3, 0);
                assert!(v.valid.is_none() && v.tracks_3d.is_none());
                let v = ds.video(1).unwrap();
                check_tracks(&v, (3, 2), 1, true);
                check_raw_frames(&v, &p, 2, 1);
                assert!(ds.video(2).is_err());
            }
        }
    }
}

#[test]
fn rgb_stacking_list() {
    for np in numpys() {
        for proto in 2..=5 {
            let p = np.join(format!("tapvid/rgbs_p{proto}.pkl"));
            let ds = open(&p, Format::Auto);
            assert_eq!(ds.len(), 2);
            assert_eq!((ds.name(0), ds.name(1)), ("video_0", "video_1"));
            let v = ds.video(1).unwrap();
            assert_eq!(v.name, "video_1");
            check_tracks(&v, (3, 2), 1, false);
            check_raw_frames(&v, &p, 2, 1);
        }
    }
}

#[test]
fn big_endian_fortran_arrays() {
    for np in numpys() {
        for proto in 2..=5 {
            let p = np.join(format!("tapvid/misc_p{proto}.pkl"));
            let v = open(&p, Format::TapvidPickle).video(0).unwrap();
            check_tracks(&v, (4, 3), 0, false);
            check_raw_frames(&v, &p, 3, 0);
        }
    }
}

#[test]
fn kinetics_shards_undo_the_half_pixel_shift() {
    for np in numpys() {
        for proto in 2..=5 {
            let p = np.join(format!("kinetics/kinetics_p{proto}.pkl"));
            assert_eq!(
                data::detect(&p).unwrap(),
                Format::Kinetics,
                "{}",
                p.display()
            );
            let ds = open(&p, Format::Auto);
            assert_eq!(ds.format(), Format::Kinetics);
            assert_eq!(ds.len(), 2);
            assert_eq!(ds.name(0), "video_0");
            let v = ds.video(0).unwrap();
            assert!(matches!(v.frames, Frames::Encoded { .. }));
            check_tracks(&v, (4, 3), 0, false);
            check_jpeg_frames(&v, &p, 3, 0);
            let v = ds.video(1).unwrap();
            check_tracks(&v, (3, 2), 1, false);
            check_jpeg_frames(&v, &p, 2, 1);
        }
        let p = np.join("kinetics/kinetics_obj_p4.pkl");
        assert_eq!(data::detect(&p).unwrap(), Format::Kinetics);
        let v = open(&p, Format::Kinetics).video(0).unwrap();
        check_tracks(&v, (4, 3), 0, false);
        check_jpeg_frames(&v, &p, 3, 0);
    }
}

#[test]
fn kinetics_folder_of_shards() {
    let dir = tempfile::tempdir().unwrap();
    let src = fixtures().join("np2/kinetics");
    for (i, f) in ["kinetics_p3.pkl", "kinetics_p5.pkl"].iter().enumerate() {
        std::fs::copy(src.join(f), dir.path().join(format!("{i:04}_of_0002.pkl"))).unwrap();
    }
    assert_eq!(data::detect(dir.path()).unwrap(), Format::Kinetics);
    let ds = open(dir.path(), Format::Auto);
    assert_eq!(ds.len(), 4);
    assert_eq!(ds.name(2), "0001_of_0002/video_0");
    let v = ds.video(3).unwrap();
    assert_eq!(v.name, "0001_of_0002/video_1");
    check_tracks(&v, (3, 2), 1, false);
}

fn field_err(e: &Error) -> (String, String) {
    match e {
        Error::Field { field, msg, .. } => (field.clone(), msg.clone()),
        other => panic!("expected a field error, got {other:?}"),
    }
}

#[test]
fn bad_tapvid_pickles() {
    for np in numpys() {
        let t = |name: &str| np.join(format!("tapvid/{name}.pkl"));
        let e = err_of(open(&t("bad_dtype"), Format::TapvidPickle).video(0));
        let (field, msg) = field_err(&e);
        assert_eq!(field, "bear/points");
        assert!(msg.contains("<i4") && msg.contains("float"), "{msg}");
        assert!(e.to_string().contains("bad_dtype.pkl"), "{e}");

        let (field, msg) = field_err(&err_of(
            open(&t("bad_shape"), Format::TapvidPickle).video(0),
        ));
        assert_eq!(field, "bear/occluded");
        assert!(msg.contains("[4, 5]"), "{msg}");

        let (field, msg) = field_err(&err_of(
            open(&t("bad_nan_visible"), Format::TapvidPickle).video(0),
        ));
        assert_eq!(field, "bear/tracks");
        assert!(
            msg.contains("track 1 frame 1") && msg.contains("not finite"),
            "{msg}"
        );

        for (name, want) in [
            ("bad_global", "datetime.date"),
            ("bad_out_of_band", "out-of-band"),
        ] {
            let p = t(name);
            match data::open(&p, Format::TapvidPickle) {
                Err(e @ Error::Format { .. }) => {
                    let s = e.to_string();
                    assert!(s.contains(want) && s.contains(name), "{s}");
                }
                Err(e) => panic!("{name}: wrong error {e:?}"),
                Ok(_) => panic!("{name}: no error"),
            }
        }
    }
}

#[test]
fn a_kinetics_shard_read_as_davis_says_so() {
    let p = fixtures().join("np2/kinetics/kinetics_p4.pkl");
    let (field, msg) = field_err(&err_of(open(&p, Format::TapvidPickle).video(0)));
    assert_eq!(field, "video_0/video");
    assert!(msg.contains("kinetics"), "{msg}");
}

#[test]
fn truncated_pickles_are_format_errors() {
    let dir = tempfile::tempdir().unwrap();
    for np in numpys() {
        for proto in 2..=5 {
            for kind in ["tapvid/davis", "kinetics/kinetics"] {
                let src = np.join(format!("{kind}_p{proto}.pkl"));
                let bytes = std::fs::read(&src).unwrap();
                let dst = dir.path().join("cut.pkl");
                let step = (bytes.len() / 97).max(1);
                for len in (0..bytes.len()).step_by(step) {
                    std::fs::write(&dst, &bytes[..len]).unwrap();
                    match data::open(&dst, Format::Auto) {
                        Err(Error::Format { path, msg }) => {
                            assert_eq!(path, dst);
                            assert!(!msg.is_empty());
                        }
                        Err(Error::Io { .. }) if len == 0 => {}
                        Err(e) => panic!("{} cut at {len}: unexpected {e:?}", src.display()),
                        Ok(_) => panic!("{} cut at {len}: no error", src.display()),
                    }
                }
            }
        }
    }
}

fn rng(seed: &mut u64) -> u64 {
    *seed ^= *seed << 13;
    *seed ^= *seed >> 7;
    *seed ^= *seed << 17;
    *seed
}

/// Loads everything a dataset offers, decoding every frame; must never panic.
fn exercise(path: &Path, format: Format) {
    if let Ok(ds) = data::open(path, format) {
        for i in 0..ds.len() {
            if let Ok(v) = ds.video(i) {
                for t in 0..v.frames.len() {
                    let _ = v.frames.get(t, path);
                }
            }
        }
    }
}

/// The stable-Rust stand-in for the cargo-fuzz targets: thousands of random byte flips,
/// insertions and truncations of real fixtures, which must give errors, never panics.
#[test]
fn mutated_fixtures_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let np = fixtures().join("np2");
    let mut seed = 0x9e37_79b9_7f4a_7c15u64;
    let cases: Vec<(PathBuf, Format)> = vec![
        (np.join("tapvid/davis_p2.pkl"), Format::TapvidPickle),
        (np.join("tapvid/davis_p4.pkl"), Format::TapvidPickle),
        (np.join("tapvid/misc_p5.pkl"), Format::TapvidPickle),
        (
            fixtures().join("np1/tapvid/rgbs_p3.pkl"),
            Format::TapvidPickle,
        ),
        (np.join("kinetics/kinetics_p5.pkl"), Format::Kinetics),
        (np.join("kinetics/kinetics_obj_p4.pkl"), Format::Kinetics),
        (np.join("tapvid3d/clip_a.npz"), Format::Tapvid3d),
    ];
    let iters: usize = std::env::var("READERS_MUTATIONS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(400);
    for (src, format) in &cases {
        let orig = std::fs::read(src).unwrap();
        let ext = src.extension().unwrap().to_str().unwrap();
        let dst = dir.path().join(format!("m.{ext}"));
        for _ in 0..iters {
            let mut b = orig.clone();
            let edits = 1 + rng(&mut seed) % 4;
            for _ in 0..edits {
                let pos = (rng(&mut seed) as usize) % b.len().max(1);
                match rng(&mut seed) % 5 {
                    0 => b.truncate(pos),
                    1 => b.insert(pos.min(b.len()), rng(&mut seed) as u8),
                    2 if !b.is_empty() => {
                        b.remove(pos.min(b.len() - 1));
                    }
                    _ if !b.is_empty() => {
                        let p = pos.min(b.len() - 1);
                        b[p] ^= 1 << (rng(&mut seed) % 8);
                    }
                    _ => {}
                }
            }
            std::fs::write(&dst, &b).unwrap();
            exercise(&dst, *format);
            exercise(&dst, Format::Auto);
            // The parser alone, on bytes in memory.
            let _ = pointst3r::io::pickle::parse(&pointst3r::io::Bytes::owned(b), &dst);
        }
    }
}

#[test]
fn egopoints_folders() {
    for np in numpys() {
        let root = np.join("egopoints");
        assert_eq!(data::detect(&root).unwrap(), Format::Egopoints);
        assert_eq!(
            data::detect(&root.join("seq_b")).unwrap(),
            Format::Egopoints
        );
        let ds = open(&root, Format::Auto);
        assert_eq!(ds.len(), 2);
        assert_eq!((ds.name(0), ds.name(1)), ("seq_a", "seq_b"));
        for (i, (t, n, s)) in [(3usize, 4usize, 0usize), (2, 3, 1)]
            .into_iter()
            .enumerate()
        {
            let v = ds.video(i).unwrap();
            assert_eq!(v.tracks.shape(), [n, t, 2]);
            let valid = v.valid.as_ref().unwrap();
            for a in 0..n {
                for b in 0..t {
                    let (x, y) = px(a, b, s);
                    assert_eq!(v.tracks[[a, b, 0]], x as f32);
                    assert_eq!(v.tracks[[a, b, 1]], y as f32);
                    let is_valid = !(a == n - 1 && b == t - 1);
                    let visible = !(occ(a, b) || (a == 1 && b == t - 1));
                    assert_eq!(valid[[a, b]], is_valid);
                    assert_eq!(v.occluded[[a, b]], !(visible && is_valid), "{a} {b}");
                }
            }
            let Frames::Files { paths, .. } = &v.frames else {
                panic!("expected frame files")
            };
            assert_eq!(paths.len(), t);
            assert!(paths[0].ends_with("rgbs/frame_0000000001.jpg"));
            check_jpeg_frames(&v, &root, t, s);
            if i == 0 {
                assert_eq!(v.dynamic, Some(vec![true, false, true, false]));
            } else {
                assert_eq!(v.dynamic, None);
            }
        }
        let eg = egopoints::open_egopoints(&root).unwrap();
        let x = eg.extras(0).unwrap();
        assert_eq!(x.out_of_view.shape(), [4, 3]);
        assert!(x.out_of_view[[1, 2]] && x.out_of_view.iter().filter(|&&b| b).count() == 1);
        assert!(!x.vis_valid[[3, 2]] && x.vis_valid[[0, 0]]);
        assert!(x.occluded_in_view[[0, 0]] && !x.occluded_in_view[[1, 2]]);
    }
}

#[test]
fn egopoints_missing_frame_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    std::fs::create_dir_all(seq.join("rgbs")).unwrap();
    let src = fixtures().join("np2/egopoints/seq_a");
    std::fs::copy(src.join("annot.npz"), seq.join("annot.npz")).unwrap();
    for f in ["frame_0000000001.jpg", "frame_0000000002.jpg"] {
        std::fs::copy(src.join("rgbs").join(f), seq.join("rgbs").join(f)).unwrap();
    }
    let e = err_of(open(&seq, Format::Egopoints).video(0));
    assert!(e.to_string().contains("frame_0000000003.jpg"), "{e}");
}

#[test]
fn pointodyssey_sequences() {
    for np in numpys() {
        let root = np.join("pointodyssey");
        assert_eq!(data::detect(&root).unwrap(), Format::Pointodyssey);
        let ds = open(&root, Format::Auto);
        assert_eq!(ds.len(), 1);
        assert_eq!(ds.name(0), "seq_a");
        let v = ds.video(0).unwrap();
        let (n, t) = (4, 3);
        assert_eq!(v.tracks.shape(), [n, t, 2]);
        let p3 = v.tracks_3d.as_ref().unwrap();
        assert_eq!(v.points_3d_frame, Some(PointsFrame::World));
        let valid = v.valid.as_ref().unwrap();
        for a in 0..n {
            for b in 0..t {
                let (x, y) = px(a, b, 0);
                assert_eq!(
                    (v.tracks[[a, b, 0]], v.tracks[[a, b, 1]]),
                    (x as f32, y as f32)
                );
                assert_eq!(
                    [p3[[a, b, 0]], p3[[a, b, 1]], p3[[a, b, 2]]],
                    [a as f32, b as f32 * 0.5, 2.0 + a as f32 + b as f32]
                );
                let ok = !(a == 1 && b == 0);
                assert_eq!(valid[[a, b]], ok);
                assert_eq!(v.occluded[[a, b]], occ(a, b) || !ok);
            }
        }
        let k = v.intrinsics.as_ref().unwrap();
        assert_eq!(
            k,
            &vec![
                [20.0, 21.0, 8.0, 6.0],
                [21.0, 21.0, 8.0, 6.0],
                [22.0, 21.0, 8.0, 6.0]
            ]
        );
        let e = v.extrinsics_w2c.as_ref().unwrap();
        assert_eq!(e[2][0][3], 2.0);
        assert_eq!(e[1][1][1], 1.0);
        check_jpeg_frames(&v, &root, t, 0);
    }
}

#[test]
fn pointodyssey_wrong_shapes_and_truncation() {
    use pointst3r::io::npz::NpzWriter;
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    let src = fixtures().join("np2/pointodyssey/seq_a");
    std::fs::create_dir_all(seq.join("rgbs")).unwrap();
    for t in 0..3 {
        let f = format!("rgb_{t:05}.jpg");
        std::fs::copy(src.join("rgbs").join(&f), seq.join("rgbs").join(&f)).unwrap();
    }
    // trajs_2d with 3 coordinates.
    let mut w = NpzWriter::create_stored(seq.join("anno.npz")).unwrap();
    w.add("trajs_2d", &[3, 4, 3], &[0f32; 36]).unwrap();
    w.add("visibs", &[3, 4], &[true; 12]).unwrap();
    w.finish().unwrap();
    let (field, msg) = field_err(&err_of(open(&seq, Format::Pointodyssey).video(0)));
    assert_eq!(field, "trajs_2d");
    assert!(msg.contains("[3, 4, 3]"), "{msg}");
    // visibs of the wrong length.
    let mut w = NpzWriter::create_stored(seq.join("anno.npz")).unwrap();
    w.add("trajs_2d", &[3, 4, 2], &[1f32; 24]).unwrap();
    w.add("visibs", &[3, 5], &[true; 15]).unwrap();
    w.finish().unwrap();
    let (field, _) = field_err(&err_of(open(&seq, Format::Pointodyssey).video(0)));
    assert_eq!(field, "visibs");
    // NaN on a visible point.
    let mut w = NpzWriter::create_stored(seq.join("anno.npz")).unwrap();
    let mut tr = [1f32; 24];
    tr[5] = f32::NAN;
    w.add("trajs_2d", &[3, 4, 2], &tr).unwrap();
    w.add("visibs", &[3, 4], &[true; 12]).unwrap();
    w.finish().unwrap();
    let (field, msg) = field_err(&err_of(open(&seq, Format::Pointodyssey).video(0)));
    assert_eq!(field, "seq/tracks");
    assert!(msg.contains("not finite"), "{msg}");
    // Truncated archives.
    let bytes = std::fs::read(src.join("anno.npz")).unwrap();
    for len in (0..bytes.len()).step_by(bytes.len() / 37) {
        std::fs::write(seq.join("anno.npz"), &bytes[..len]).unwrap();
        assert!(
            open(&seq, Format::Pointodyssey).video(0).is_err(),
            "cut at {len}"
        );
    }
}

#[test]
fn tapvid3d_clips() {
    for np in numpys() {
        let root = np.join("tapvid3d");
        assert_eq!(data::detect(&root).unwrap(), Format::Tapvid3d);
        assert_eq!(
            data::detect(&root.join("clip_b.npz")).unwrap(),
            Format::Tapvid3d
        );
        let ds = open(&root, Format::Auto);
        assert_eq!(ds.len(), 2);
        assert_eq!((ds.name(0), ds.name(1)), ("clip_a", "clip_b"));
        for (i, (t, n, s)) in [(3usize, 4usize, 0usize), (2, 3, 1)]
            .into_iter()
            .enumerate()
        {
            let v = ds.video(i).unwrap();
            assert_eq!(v.points_3d_frame, Some(PointsFrame::Camera));
            assert_eq!(
                v.intrinsics.as_ref().unwrap(),
                &vec![[20.0, 22.0, 8.0, 6.0]; t]
            );
            let p3 = v.tracks_3d.as_ref().unwrap();
            for a in 0..n {
                for b in 0..t {
                    let x = 0.1 * a as f64 - 0.1;
                    let y = 0.05 * b as f64 + 0.01 * s as f64;
                    let z = if a == 0 && b == 0 {
                        -1.0
                    } else {
                        1.0 + 0.5 * a as f64
                    };
                    assert!((f64::from(p3[[a, b, 2]]) - z).abs() < 1e-6);
                    assert_eq!(v.occluded[[a, b]], occ(a, b), "{a} {b}");
                    if z < 0.0 {
                        assert!(v.tracks[[a, b, 0]].is_nan());
                        continue;
                    }
                    let (u, w) = (20.0 * x / z + 8.0, 22.0 * y / z + 6.0);
                    assert!((f64::from(v.tracks[[a, b, 0]]) - u).abs() < 1e-4);
                    assert!((f64::from(v.tracks[[a, b, 1]]) - w).abs() < 1e-4);
                }
            }
            let q = v.queries_txy.as_ref().unwrap();
            assert_eq!(q.shape(), [n, 3]);
            for a in 0..n {
                assert_eq!(
                    [q[[a, 0]], q[[a, 1]], q[[a, 2]]],
                    [(a % t) as f32, 1.0 + a as f32, 2.0 + a as f32]
                );
            }
            assert_eq!(v.extrinsics_w2c.is_some(), i == 0);
            if i == 0 {
                assert_eq!(v.extrinsics_w2c.as_ref().unwrap()[2][2][3], 1.0);
            }
            check_jpeg_frames(&v, &root, t, s);
        }
    }
}

#[test]
fn detect_rejects_unknown_things() {
    let dir = tempfile::tempdir().unwrap();
    assert!(data::detect(dir.path()).is_err());
    let f = dir.path().join("x.txt");
    std::fs::write(&f, b"hello").unwrap();
    assert!(data::detect(&f).is_err());
    assert!(matches!(
        data::detect(&dir.path().join("missing")),
        Err(Error::Io { .. })
    ));
    std::fs::write(
        dir.path().join("dataset.json"),
        br#"{"format": "pointst3r-synth", "version": 1}"#,
    )
    .unwrap();
    assert_eq!(data::detect(dir.path()).unwrap(), Format::Synth);
    assert_eq!(
        data::detect(&dir.path().join("dataset.json")).unwrap(),
        Format::Synth
    );
    let davis_dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        fixtures().join("np2/tapvid/davis_p4.pkl"),
        davis_dir.path().join("robotap_split0.pkl"),
    )
    .unwrap();
    let e = data::detect(davis_dir.path()).unwrap_err();
    assert!(e.to_string().contains("open one file"), "{e}");
    let egopoints_npz = fixtures().join("np2/egopoints/seq_a/annot.npz");
    assert!(data::detect(&egopoints_npz).is_err());
}

#[test]
fn frames_are_ranges_of_the_memory_map() {
    use pointst3r::io::Bytes;
    for proto in 3..=5 {
        let p = fixtures().join(format!("np2/tapvid/davis_p{proto}.pkl"));
        let v = open(&p, Format::TapvidPickle).video(0).unwrap();
        let Frames::Raw { data, .. } = &v.frames else {
            panic!("raw frames expected")
        };
        assert!(matches!(data, Bytes::Mapped { .. }), "protocol {proto}");
        let p = fixtures().join(format!("np1/kinetics/kinetics_p{proto}.pkl"));
        let v = open(&p, Format::Kinetics).video(0).unwrap();
        let Frames::Encoded { images, .. } = &v.frames else {
            panic!("encoded frames expected")
        };
        assert!(images.iter().all(|b| matches!(b, Bytes::Mapped { .. })));
    }
    // TAP-Vid-3D clips written by `numpy.savez` (stored) are mapped too.
    let p = fixtures().join("np2/tapvid3d/clip_a.npz");
    let v = open(&p, Format::Tapvid3d).video(0).unwrap();
    let Frames::Encoded { images, .. } = &v.frames else {
        panic!("encoded frames expected")
    };
    assert!(images.iter().all(|b| matches!(b, Bytes::Mapped { .. })));
}
