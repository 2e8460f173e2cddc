//! `eval --3d` against tapnet's own 3D metric code (`tests/fixtures/metrics/eval3d_golden.json`,
//! made by `make_eval3d_golden.py` from the TAP-Vid-3D fixture clips and predictions in our
//! layout: one file our evaluation wrote, one numpy wrote).

use std::path::{Path, PathBuf};

use pointst3r::data::{self, Format};
use pointst3r::eval::three_d::{self, Camera, Lifting, Options3d};
use pointst3r::eval::{
    evaluate_with, score_predictions_with, PredictionWriter, PredictionsFile, Shard, StaticTracker,
    Tracker,
};
use pointst3r::io::npz::NpzReader;
use pointst3r::metrics::tapvid3d::{tapvid3d_metrics_with_depth, Scaling, Thresholds3d};
use pointst3r::metrics::QueryMode;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn clips() -> PathBuf {
    fixtures().join("np2/tapvid3d")
}

fn golden() -> serde_json::Value {
    let text = std::fs::read_to_string(fixtures().join("metrics/eval3d_golden.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

const SCALINGS: [(&str, Scaling); 6] = [
    ("median", Scaling::Median),
    ("mean", Scaling::Mean),
    ("none", Scaling::None),
    ("per_trajectory", Scaling::PerTrajectory),
    ("median_on_queries", Scaling::MedianOnQueries),
    ("reproduce_2d", Scaling::Reproduce2d),
];

fn assert_metrics_equal(ours: &pointst3r::metrics::Metrics, want: &serde_json::Value, what: &str) {
    let want = want.as_object().unwrap();
    assert_eq!(ours.len(), want.len(), "{what}: keys");
    for (k, v) in want {
        let o = ours.get(k).unwrap_or_else(|| panic!("{what}: no {k}"));
        match v.as_f64() {
            Some(v) => assert!((o - v).abs() <= 1e-12, "{what} {k}: ours {o}, tapnet {v}"),
            None => assert!(o.is_nan(), "{what} {k}: ours {o}, tapnet NaN"),
        }
    }
}

/// Every clip, predictions file and scaling: our metrics in the query cameras equal tapnet's
/// (the static-camera clip through tapnet's exact evaluate_model call, with both threshold
/// kinds; the clip with cameras with the ground truth moved to the query cameras in numpy).
#[test]
fn metrics_equal_tapnet_on_predictions_in_our_layout() {
    let g = golden();
    let ds = data::open(&clips(), Format::Auto).unwrap();
    let mut checked = 0;
    for i in 0..ds.len() {
        let video = ds.video(i).unwrap();
        let (queries, own) = three_d::queries(&video, QueryMode::First).unwrap();
        assert!(own, "TAP-Vid-3D clips prescribe their queries");
        let truth = three_d::truth(&video, &queries).unwrap();
        let clip = &g["clips"][&video.name];
        for file in ["static", "noisy"] {
            let path = fixtures().join(format!("metrics/eval3d_{file}.npz"));
            let pred = PredictionsFile::open(&path)
                .unwrap()
                .predict(&video, &queries)
                .unwrap();
            let xyz = pred.xyz.as_ref().expect("the file has tracks_3d");
            for (name, scaling) in SCALINGS {
                let entry = clip[file][name].as_object().unwrap();
                for (kind, want) in entry {
                    let thresholds = match kind.as_str() {
                        "adaptive" => Thresholds3d::DepthAdaptive,
                        "fixed" => Thresholds3d::FixedTapnet,
                        k => panic!("{k}"),
                    };
                    let m = tapvid3d_metrics_with_depth(
                        truth.occluded.view(),
                        truth.xyz.view(),
                        pred.occluded.view(),
                        xyz.view(),
                        truth.intrinsics,
                        scaling,
                        Some(queries.query_points.view()),
                        &thresholds,
                        Some(truth.depth.view()),
                    )
                    .unwrap();
                    let what = format!("{} {file} {name} {kind}", video.name);
                    assert_metrics_equal(&m, want, &what);
                    checked += 1;
                }
            }
        }
    }
    // clip_a (cameras): 2 files x 6 scalings, fixed only; clip_b (static): both kinds.
    assert_eq!(checked, 2 * 6 + 2 * 6 * 2);
}

/// The whole evaluation (`eval --3d`, tapnet's protocol, static-camera clip) reports those
/// numbers, and what it writes is the committed file the golden values were computed on.
#[test]
fn eval_3d_reports_the_golden_values_and_writes_the_golden_input() {
    let g = golden();
    let ds = data::open(&clips(), Format::Auto).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("static.npz");
    let mut w = PredictionWriter::create(&out).unwrap();
    let opts = Options3d {
        scaling: Scaling::Median,
        lifting: Lifting::GroundTruthDepth,
    };
    let r = evaluate_with(
        ds.as_ref(),
        &mut StaticTracker,
        QueryMode::First,
        Shard::ALL,
        Some(&opts),
        Some(&mut w),
        &mut |_| {},
    )
    .unwrap();
    w.finish().unwrap();
    assert_eq!(r.queries, Some("dataset"));
    let b = r.videos.iter().find(|v| v.name == "clip_b").unwrap();
    let b3 = b.three_d.as_ref().unwrap();
    assert_eq!(b3.camera, Camera::AssumedStatic);
    assert_metrics_equal(
        &b3.all.tapnet,
        &g["clips"]["clip_b"]["static"]["median"]["adaptive"],
        "eval clip_b",
    );
    let a = r.videos.iter().find(|v| v.name == "clip_a").unwrap();
    assert_eq!(a.three_d.as_ref().unwrap().camera, Camera::Extrinsics);
    assert!(r.table().contains("camera taken as static"));
    // Same arrays, bit for bit, as the committed input of the golden values.
    let mut ours = NpzReader::open(&out).unwrap();
    let mut theirs = NpzReader::open(fixtures().join("metrics/eval3d_static.npz")).unwrap();
    for clip in ["clip_a", "clip_b"] {
        for key in ["query_points", "tracks", "tracks_3d"] {
            let k = format!("{clip}/{key}");
            let nd = if key == "query_points" { 2 } else { 3 };
            let (x, y) = (
                ours.read_f32(&k, nd).unwrap(),
                theirs.read_f32(&k, nd).unwrap(),
            );
            assert_eq!(x.shape(), y.shape(), "{k}");
            for (p, q) in x.iter().zip(y.iter()) {
                assert!(
                    p.to_bits() == q.to_bits() || (p.is_nan() && q.is_nan()),
                    "{k}"
                );
            }
        }
    }
    // Read back through --predictions: the same 3D scores.
    let again = score_predictions_with(
        ds.as_ref(),
        &[out],
        QueryMode::First,
        Shard::ALL,
        Some(&Options3d::default()),
        &mut |_| {},
    )
    .unwrap();
    let (x, y) = (r.three_d.unwrap(), again.three_d.unwrap());
    assert_eq!(x.mean, y.mean);
    assert_eq!(y.lifting, "tracker");
}

/// A dataset without 3D ground truth is refused by name; so is a 2D tracker without a lift.
#[test]
fn refusals_name_the_dataset_and_the_way_out() {
    let pickle = fixtures().join("np2/tapvid/davis_p5.pkl");
    let ds = data::open(&pickle, Format::Auto).unwrap();
    let e = evaluate_with(
        ds.as_ref(),
        &mut StaticTracker,
        QueryMode::First,
        Shard::ALL,
        Some(&Options3d {
            scaling: Scaling::Median,
            lifting: Lifting::GroundTruthDepth,
        }),
        None,
        &mut |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("davis_p5.pkl") && e.contains("no 3D ground truth") && e.contains("tracks_3d"),
        "{e}"
    );
    let ds = data::open(&clips(), Format::Auto).unwrap();
    let e = evaluate_with(
        ds.as_ref(),
        &mut StaticTracker,
        QueryMode::First,
        Shard::ALL,
        Some(&Options3d::default()),
        None,
        &mut |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("static") && e.contains("--lift"), "{e}");
}
