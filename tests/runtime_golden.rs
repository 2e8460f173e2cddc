//! The Rust runtime against the PyTorch golden files (models/golden, written by
//! `python -m pointst3r_net golden`): encoder tokens, descriptors, and end-to-end tracks.

use std::path::{Path, PathBuf};

use pointst3r::io::npz::NpzReader;
use std::sync::Arc;

use pointst3r::{Bundle, ModelTracker, Network, PointTracker, Query, TrackerOptions};

fn golden() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models/golden")
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn rgb(frames: &ndarray::ArrayD<f32>, t: usize) -> image::RgbImage {
    let (h, w) = (frames.shape()[1], frames.shape()[2]);
    let mut img = image::RgbImage::new(w as u32, h as u32);
    for y in 0..h {
        for x in 0..w {
            let p = [0, 1, 2].map(|c| frames[[t, y, x, c]] as u8);
            img.put_pixel(x as u32, y as u32, image::Rgb(p));
        }
    }
    img
}

#[test]
fn descriptors_match_pytorch() {
    let net = Network::load(&Bundle::open(golden().join("tiny")).unwrap()).unwrap();
    let mut z = NpzReader::open(golden().join("tiny_pair.npz")).unwrap();
    let rgb1 = z.read_f32("rgb1", 3).unwrap();
    let rgb2 = z.read_f32("rgb2", 3).unwrap();
    let to_img = |a: &ndarray::ArrayD<f32>| rgb(&a.clone().insert_axis(ndarray::Axis(0)), 0);
    let t1 = net.encode(&to_img(&rgb1)).unwrap();
    let t2 = net.encode(&to_img(&rgb2)).unwrap();
    let out = net.decode(&t1, &t2).unwrap();
    let d1 = z.read_f32("desc1", 4).unwrap();
    let d2 = z.read_f32("desc2", 4).unwrap();
    let v1 = z.read_f32("vis1", 3).unwrap();
    let e1 = max_diff(out.desc1(), d1.as_slice().unwrap());
    let e2 = max_diff(out.desc2(), d2.as_slice().unwrap());
    let ev = max_diff(out.vis1().unwrap(), v1.as_slice().unwrap());
    eprintln!("max abs diff: desc1 {e1:e}, desc2 {e2:e}, vis1 {ev:e}");
    assert!(
        e1 < 1e-4 && e2 < 1e-4 && ev < 1e-4,
        "desc1 {e1}, desc2 {e2}, vis1 {ev}"
    );
}

#[test]
fn tracks_match_the_reference_tracker() {
    let net = Network::load(&Bundle::open(golden().join("tiny")).unwrap()).unwrap();
    let tracker = ModelTracker::new(net);
    // Golden queries are (t, x, y) in network pixels; `golden_video` makes them raster pixels.
    let (images, q, mut z) = golden_video();
    let want = z.read_f32("tracks", 3).unwrap();
    let visible = z.read_bool("visible", 2).unwrap();
    let margin = z.read_f32("sim_margin", 2).unwrap();
    let t_len = images.len();
    let pred = tracker.track(&images, &q).unwrap().to_prediction();
    let (mut same, mut compared) = (0, 0);
    for i in 0..q.len() {
        for t in 0..t_len {
            if margin[[i, t]] > 1e-4 {
                compared += 1;
                let ok = (pred.tracks[[i, t, 0]] - 0.5 - want[[i, t, 0]]).abs() < 1e-4
                    && (pred.tracks[[i, t, 1]] - 0.5 - want[[i, t, 1]]).abs() < 1e-4;
                same += usize::from(ok);
            }
            assert_eq!(
                !pred.occluded[[i, t]],
                visible[[i, t]],
                "visibility of query {i} frame {t}"
            );
        }
    }
    assert!(compared > 0);
    assert_eq!(
        same, compared,
        "identical argmax on every point with a clear margin"
    );
}

/// The golden video's frames and queries. Golden queries are (t, x, y) in network pixels
/// (centres at integers); frames are at the network's size, so raster coordinates are + 0.5.
fn golden_video() -> (Vec<image::RgbImage>, Vec<Query>, NpzReader) {
    let mut z = NpzReader::open(golden().join("tiny_video.npz")).unwrap();
    let frames = z.read_f32("frames", 4).unwrap();
    let queries = z.read_f32("queries", 2).unwrap();
    let images = (0..frames.shape()[0]).map(|t| rgb(&frames, t)).collect();
    let q = queries
        .outer_iter()
        .map(|r| Query {
            t: r[0] as usize,
            x: r[1] + 0.5,
            y: r[2] + 0.5,
        })
        .collect();
    (images, q, z)
}

#[test]
fn tracks_3d_match_the_reference_tracker() {
    let bundle = Bundle::open(golden().join("tiny")).unwrap();
    let opts = TrackerOptions {
        three_d: true,
        ..TrackerOptions::default()
    };
    let tracker = ModelTracker::load(&bundle, opts).unwrap();
    let (images, q, mut z) = golden_video();
    let want = z.read_f32("tracks_3d", 3).unwrap();
    let margin = z.read_f32("sim_margin", 2).unwrap();
    let got = tracker.track(&images, &q).unwrap();
    let mut worst = 0f32;
    for i in 0..q.len() {
        for t in 0..images.len() {
            // The 3D point is read at the match: compare where the match is unambiguous, and
            // always in the query frame.
            if margin[[i, t]] > 1e-4 || t == q[i].t {
                let p = got.get(i, t).xyz;
                for c in 0..3 {
                    worst = worst.max((p[c] - want[[i, t, c]]).abs());
                }
            }
        }
    }
    eprintln!("3D max abs diff {worst:e}");
    assert!(worst < 1e-4, "3D max abs diff {worst}");
}

#[test]
fn streaming_equals_batch() {
    let bundle = Bundle::open(golden().join("tiny")).unwrap();
    let net = Arc::new(Network::load(&bundle).unwrap());
    let (images, q, _) = golden_video();
    let size = images[0].dimensions();
    let run = |threads: usize, stream: bool| {
        let opts = TrackerOptions {
            threads,
            ..TrackerOptions::default()
        };
        let mut t = PointTracker::new(net.clone(), size, &q, opts).unwrap();
        if stream {
            for (k, f) in images.iter().enumerate() {
                assert_eq!(t.push_frame(f).unwrap(), k);
                // Queries whose frame has arrived have a point in every frame so far.
                for (i, qi) in q.iter().enumerate() {
                    for s in 0..=k {
                        assert_eq!(
                            t.frame(s).unwrap()[i].is_pending(),
                            qi.t > k,
                            "query {i} frame {s}"
                        );
                    }
                }
            }
        } else {
            t.push_frames(&images).unwrap();
        }
        t.tracks().unwrap()
    };
    let batch = run(2, false);
    for (threads, stream) in [(1, true), (2, true), (1, false)] {
        let other = run(threads, stream);
        for i in 0..q.len() {
            for t in 0..images.len() {
                let (a, b) = (batch.get(i, t), other.get(i, t));
                let bits = |p: pointst3r::TrackPoint| {
                    [p.x, p.y, p.score, p.xyz[0], p.xyz[1], p.xyz[2]].map(f32::to_bits)
                };
                assert!(
                    bits(a) == bits(b) && a.visible == b.visible,
                    "query {i} frame {t}, {threads} threads, streaming {stream}: {a:?} vs {b:?}"
                );
            }
        }
    }
}

/// With a history of `k` frames the tracker keeps between `k` and `2k` frames of points once
/// every query frame has arrived, and those it keeps are the ones it would have kept anyway.
#[test]
fn history_bounds_the_track_buffer() {
    let bundle = Bundle::open(golden().join("tiny")).unwrap();
    let net = Arc::new(
        Network::load_with(
            &bundle,
            TrackerOptions {
                three_d: true,
                ..TrackerOptions::default()
            }
            .load_options(),
        )
        .unwrap(),
    );
    let (images, q, _) = golden_video();
    let size = images[0].dimensions();
    let last_query = q.iter().map(|q| q.t).max().unwrap();
    let frames = 4 * images.len();
    let opts = TrackerOptions {
        threads: 1,
        three_d: true,
        ..TrackerOptions::default()
    };
    let mut all = PointTracker::new(net.clone(), size, &q, opts).unwrap();
    let k = 3;
    let mut windowed = PointTracker::new(
        net.clone(),
        size,
        &q,
        TrackerOptions {
            history: Some(k),
            ..opts
        },
    )
    .unwrap();
    let bits = |p: &pointst3r::TrackPoint| {
        [p.x, p.y, p.score, p.xyz[0], p.xyz[1], p.xyz[2]].map(f32::to_bits)
    };
    for t in 0..frames {
        let f = &images[t % images.len()];
        assert_eq!(all.push_frame(f).unwrap(), t);
        assert_eq!(windowed.push_frame(f).unwrap(), t);
        let first = windowed.first_kept_frame();
        if t <= last_query {
            assert_eq!(first, 0, "frame {t}: dropped before the last query frame");
        } else {
            let kept = t + 1 - first;
            assert!(kept >= k && kept <= 2 * k, "frame {t}: {kept} frames kept");
        }
        for s in 0..=t {
            match windowed.frame(s) {
                None => assert!(s < first),
                Some(w) => {
                    assert!(s >= first);
                    // Points of frames older than the newest no longer change, so the kept
                    // ones equal the unbounded tracker's.
                    let a = all.frame(s).unwrap();
                    for (i, (pa, pw)) in a.iter().zip(w).enumerate() {
                        assert!(
                            bits(pa) == bits(pw) && pa.visible == pw.visible,
                            "frame {s} query {i}"
                        );
                    }
                }
            }
        }
        assert!(windowed.frame(t + 1).is_none());
    }
    assert!(windowed.first_kept_frame() > 0);
    let err = windowed.tracks().unwrap_err().to_string();
    assert!(err.contains("dropped"), "{err}");
    assert_eq!(all.tracks().unwrap().num_frames(), frames);
    // Tokens: only the query frames' are kept once all have arrived.
    let mut qf: Vec<usize> = q.iter().map(|q| q.t).collect();
    qf.sort_unstable();
    qf.dedup();
    assert_eq!(windowed.kept_tokens(), qf.len());
}

#[test]
fn tracker_rejects_bad_queries_and_frames() {
    let bundle = Bundle::open(golden().join("tiny")).unwrap();
    let net = Arc::new(Network::load(&bundle).unwrap());
    let opts = TrackerOptions::default();
    let bad = [
        Query {
            t: 0,
            x: f32::NAN,
            y: 1.0,
        },
        Query {
            t: 0,
            x: -1.0,
            y: 1.0,
        },
        Query {
            t: 0,
            x: 1.0,
            y: 48.5,
        },
    ];
    for q in bad {
        let e = PointTracker::new(net.clone(), (64, 48), &[q], opts)
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("query 0"), "{e}");
    }
    let q = [Query {
        t: 3,
        x: 1.0,
        y: 1.0,
    }];
    let mut t = PointTracker::new(net.clone(), (64, 48), &q, opts).unwrap();
    let e = t
        .push_frame(&image::RgbImage::new(32, 48))
        .unwrap_err()
        .to_string();
    assert!(e.contains("32x48") && e.contains("64x48"), "{e}");
    t.push_frame(&image::RgbImage::new(64, 48)).unwrap();
    let e = t.tracks().unwrap_err().to_string();
    assert!(e.contains("frame 3") && e.contains("only 1 frames"), "{e}");
    let e = PointTracker::new(
        net,
        (64, 48),
        &q,
        TrackerOptions {
            three_d: true,
            ..opts
        },
    )
    .err()
    .expect("no pointmap loaded")
    .to_string();
    assert!(e.contains("pointmap"), "{e}");
}

/// The paper scripts' pixel convention: on frames twice the network's size, a query at
/// network point p is `2 p` (raster: `2 (p + 0.5)`), and a matched network pixel j comes back
/// as `2 j` (raster: `2 (j + 0.5)`): both conventions land on the same network pixels.
#[test]
fn pixel_conventions_map_to_the_same_network_pixels() {
    use pointst3r::PixelConvention;
    let bundle = Bundle::open(golden().join("tiny")).unwrap();
    let (images, q, _) = golden_video();
    let (w, h) = images[0].dimensions();
    let big: Vec<_> = images
        .iter()
        .map(|im| image::imageops::resize(im, 2 * w, 2 * h, image::imageops::FilterType::Nearest))
        .collect();
    let run = |convention, shift: f32| {
        let opts = TrackerOptions {
            convention,
            ..TrackerOptions::default()
        };
        let tracker = ModelTracker::load(&bundle, opts).unwrap();
        let qs: Vec<Query> = q
            .iter()
            .map(|p| Query {
                t: p.t,
                x: 2.0 * (p.x - 0.5 + shift),
                y: 2.0 * (p.y - 0.5 + shift),
            })
            .collect();
        tracker.track(&big, &qs).unwrap()
    };
    let raster = run(PixelConvention::Raster, 0.5);
    let paper = run(PixelConvention::PointSt3R, 0.0);
    let mut checked = 0;
    for (i, qi) in q.iter().enumerate() {
        for t in (0..images.len()).filter(|&t| t != qi.t) {
            let (a, b) = (raster.get(i, t), paper.get(i, t));
            assert_eq!(b.x.fract(), 0.0, "paper x {} is not 2 j", b.x);
            assert_eq!(b.x % 2.0, 0.0);
            assert_eq!(
                ((a.x / 2.0) - 0.5, (a.y / 2.0) - 0.5),
                (b.x / 2.0, b.y / 2.0)
            );
            assert_eq!(a.visible, b.visible);
            checked += 1;
        }
    }
    assert!(checked > 10);
}

/// `eval --protocol pointst3r` end to end on a TAP-Vid DAVIS pickle (the reader fixture) with
/// the tiny bundle: every video scored, visibility metrics present (the bundle has the head),
/// the tracker's own convention left as it was.
#[test]
fn paper_protocol_runs_on_a_davis_pickle() {
    use pointst3r::PixelConvention;
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let ds = pointst3r::data::open(
        &root.join("tests/fixtures/np2/tapvid/davis_p4.pkl"),
        pointst3r::data::Format::Auto,
    )
    .unwrap();
    let bundle = Bundle::open(golden().join("tiny")).unwrap();
    let mut tracker = ModelTracker::load(&bundle, TrackerOptions::default()).unwrap();
    let mut seen = Vec::new();
    let report = pointst3r::eval::pointst3r::evaluate(ds.as_ref(), &mut tracker, &mut |n| {
        seen.push(n.to_string())
    })
    .unwrap();
    assert_eq!(tracker.options().convention, PixelConvention::Raster);
    assert_eq!(report.videos.len(), ds.len());
    assert_eq!(seen.len(), ds.len());
    for v in &report.videos {
        let m = &v.metrics;
        assert!(
            (0.0..=100.0).contains(&m.d_avg),
            "{}: d_avg {}",
            v.name,
            m.d_avg
        );
        assert!(m.pts_within.windows(2).all(|p| p[0] <= p[1]));
        let acc = m.vis_acc.unwrap();
        assert!(
            (0.0..100.0).contains(&acc),
            "query frames always count as wrong: {acc}"
        );
    }
    let json: serde_json::Value = serde_json::from_str(&report.to_json()).unwrap();
    assert_eq!(json["protocol"], "pointst3r");
    assert!(report.table().contains("mean"));
}

/// Streaming keeps every frame's encoder tokens only until the last query frame has arrived,
/// then only the query frames': memory stays flat on a long stream, and the tracks are the
/// batch tracker's.
#[test]
fn streaming_drops_tokens_no_query_needs() {
    let bundle = Bundle::open(golden().join("tiny")).unwrap();
    let net = Arc::new(Network::load(&bundle).unwrap());
    let (images, _, _) = golden_video();
    let size = images[0].dimensions();
    let q = [
        Query {
            t: 0,
            x: 10.0,
            y: 12.0,
        },
        Query {
            t: 2,
            x: 30.0,
            y: 20.0,
        },
        Query {
            t: 0,
            x: 50.0,
            y: 40.0,
        },
    ];
    let opts = TrackerOptions {
        threads: 1,
        ..TrackerOptions::default()
    };
    let mut stream = PointTracker::new(net.clone(), size, &q, opts).unwrap();
    let mut kept = Vec::new();
    for img in &images {
        stream.push_frame(img).unwrap();
        kept.push(stream.kept_tokens());
    }
    assert_eq!(kept[..3], [1, 2, 2]);
    assert!(kept[3..].iter().all(|&k| k == 2), "{kept:?}");
    assert!(stream.tokens(0).is_some() && stream.tokens(1).is_none());
    let mut batch = PointTracker::new(net, size, &q, opts).unwrap();
    batch.push_frames(&images).unwrap();
    let (a, b) = (stream.tracks().unwrap(), batch.tracks().unwrap());
    for i in 0..q.len() {
        for t in 0..images.len() {
            let (p, r) = (a.get(i, t), b.get(i, t));
            assert_eq!(
                (p.x, p.y, p.visible, p.score),
                (r.x, r.y, r.visible, r.score),
                "query {i}, frame {t}"
            );
        }
    }
}
