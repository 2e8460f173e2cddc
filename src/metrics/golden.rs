//! Cross-check against the reference implementations: `tests/fixtures/metrics/golden.json`,
//! written by `tests/fixtures/metrics/make_golden.py` with tapnet's own functions (see the
//! README there).

use ndarray::{Array2, Array3};
use serde_json::Value;

use super::*;

fn golden() -> Value {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/metrics/golden.json"
    );
    let text = std::fs::read_to_string(path).expect("golden.json readable");
    serde_json::from_str(&text).expect("golden.json parses")
}

fn arr(v: &Value) -> &Vec<Value> {
    v.as_array().expect("a JSON array")
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap_or(f64::NAN) // null = NaN
}

fn f32s2(v: &Value) -> Array2<f32> {
    let rows = arr(v);
    let cols = rows.first().map_or(0, |r| arr(r).len());
    let flat: Vec<f32> = rows
        .iter()
        .flat_map(|r| arr(r).iter().map(|x| num(x) as f32))
        .collect();
    Array2::from_shape_vec((rows.len(), cols), flat).unwrap()
}

fn f32s3(v: &Value, last: usize) -> Array3<f32> {
    let a = arr(v);
    let t = a.first().map_or(0, |r| arr(r).len());
    let flat: Vec<f32> = a
        .iter()
        .flat_map(|r| {
            arr(r)
                .iter()
                .flat_map(|p| arr(p).iter().map(|x| num(x) as f32))
        })
        .collect();
    Array3::from_shape_vec((a.len(), t, last), flat).unwrap()
}

fn bools2(v: &Value, cols_if_empty: usize) -> Array2<bool> {
    let rows = arr(v);
    let cols = rows.first().map_or(cols_if_empty, |r| arr(r).len());
    let flat: Vec<bool> = rows
        .iter()
        .flat_map(|r| arr(r).iter().map(|x| x.as_i64().unwrap() != 0))
        .collect();
    Array2::from_shape_vec((rows.len(), cols), flat).unwrap()
}

/// Every expected key is present with the same value (1e-12, NaN = NaN) and nothing else is.
fn assert_metrics(got: &Metrics, expected: &Value, ctx: &str) {
    let exp = expected.as_object().unwrap();
    assert_eq!(
        got.0.keys().collect::<Vec<_>>(),
        {
            let mut k: Vec<_> = exp.keys().collect();
            k.sort();
            k
        },
        "{ctx}: keys"
    );
    for (k, v) in exp {
        let e = num(v);
        let g = got.get(k).unwrap();
        if e.is_nan() {
            assert!(g.is_nan(), "{ctx}: {k}: expected NaN, got {g}");
        } else {
            assert!((g - e).abs() <= 1e-12, "{ctx}: {k}: expected {e}, got {g}");
        }
    }
}

#[test]
fn tapvid_equals_tapnet_both_query_modes() {
    let g = golden();
    let mut per_mode: BTreeMap<&str, Vec<Metrics>> = BTreeMap::new();
    for (v, video) in arr(&g["tapvid"]).iter().enumerate() {
        let norm = f32s3(&video["points_norm"], 2);
        // tapnet: normalised float32 points times 256 (exact in float32).
        let tracks = norm.mapv(|x| x * 256.0);
        let occluded = bools2(&video["occluded"], 0);
        for mode in [QueryMode::First, QueryMode::Strided] {
            let case = &video["modes"][mode.as_str()];
            let ctx = format!("video {v} {mode}");
            let qs = sample_queries(occluded.view(), tracks.view(), mode).unwrap();
            let want_track: Vec<usize> = arr(&case["track"])
                .iter()
                .map(|x| x.as_u64().unwrap() as usize)
                .collect();
            assert_eq!(qs.track, want_track, "{ctx}: sampled tracks");
            let want_q = f32s2(&case["query_points"]);
            if want_track.is_empty() {
                assert!(qs.query_points.is_empty());
            } else {
                assert_eq!(qs.query_points, want_q, "{ctx}: query points");
            }
            let gt_occ = qs.gather2(occluded.view()).unwrap();
            let gt_tracks = qs.gather3(tracks.view()).unwrap();
            let pred_tracks = f32s3(&case["pred_tracks"], 2);
            let pred_occ = bools2(&case["pred_occluded"], occluded.ncols());
            let m = tapvid_metrics(
                qs.query_points.view(),
                gt_occ.view(),
                gt_tracks.view(),
                pred_occ.view(),
                pred_tracks.view(),
                mode,
            )
            .unwrap();
            assert_metrics(&m, &case["metrics"], &ctx);
            per_mode.entry(mode.as_str()).or_default().push(m);
        }
    }
    for (mode, videos) in &per_mode {
        assert_metrics(
            &mean(videos),
            &g["tapvid_mean"][*mode],
            &format!("mean {mode}"),
        );
    }
}

#[test]
fn tapvid3d_equals_tapnet_every_scaling() {
    let g = golden();
    let mut checked = 0;
    for (v, video) in arr(&g["tapvid3d"]).iter().enumerate() {
        let gt = f32s3(&video["gt_tracks"], 3);
        let pred = f32s3(&video["pred_tracks"], 3);
        let gt_occ = bools2(&video["gt_occluded"], 0);
        let pred_occ = bools2(&video["pred_occluded"], 0);
        let qp = f32s2(&video["query_points"]);
        let raw: Vec<f64> = arr(&video["fx_fy_cx_cy"]).iter().map(num).collect();
        let size = (
            video["width"].as_u64().unwrap() as u32,
            video["height"].as_u64().unwrap() as u32,
        );
        let intr =
            eval_intrinsics([raw[0], raw[1], raw[2], raw[3]], size, EVAL_RESOLUTION).unwrap();
        let want_intr: Vec<f64> = arr(&video["intrinsics_eval"]).iter().map(num).collect();
        assert_eq!(intr.to_vec(), want_intr, "video {v}: eval intrinsics");
        for (case, expected) in video["metrics"].as_object().unwrap() {
            let (scaling, thr) = case.split_once('/').unwrap();
            let scaling = match scaling {
                "median" => Scaling::Median,
                "mean" => Scaling::Mean,
                "none" => Scaling::None,
                "per_trajectory" => Scaling::PerTrajectory,
                "median_on_queries" => Scaling::MedianOnQueries,
                "reproduce_2d" => Scaling::Reproduce2d,
                other => panic!("unknown scaling {other}"),
            };
            let thresholds = match thr {
                "depth" => Thresholds3d::DepthAdaptive,
                "fixed" => Thresholds3d::FixedTapnet,
                other => panic!("unknown thresholds {other}"),
            };
            let m = tapvid3d_metrics(
                gt_occ.view(),
                gt.view(),
                pred_occ.view(),
                pred.view(),
                intr,
                scaling,
                Some(qp.view()),
                &thresholds,
            )
            .unwrap();
            assert_metrics(&m, expected, &format!("3d video {v} {case}"));
            checked += 1;
        }
    }
    assert_eq!(checked, 24);
}

#[test]
fn pips_equals_the_pips2_transcription() {
    let g = golden();
    for (v, video) in arr(&g["pips"]).iter().enumerate() {
        let gt = f32s3(&video["gt_tracks"], 2);
        let pred = f32s3(&video["pred_tracks"], 2);
        let valid = bools2(&video["valid"], 0);
        let m = pips_metrics(gt.view(), pred.view(), valid.view()).unwrap();
        let exp = video["metrics"].as_object().unwrap();
        assert_eq!(m.len(), exp.len());
        for (k, e) in exp {
            let (e, got) = (num(e), m.get(k).unwrap());
            // pips2 works in float32 and divides by 1e-6 + count.
            assert!(
                (got - e).abs() <= 1e-6 * e.abs().max(1.0),
                "pips video {v}: {k}: {e} vs {got}"
            );
        }
    }
}
