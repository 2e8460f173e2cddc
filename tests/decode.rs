//! The decoders of the matcher's output on the committed model and the bundled clip: the
//! Viterbi decoder with one candidate is the argmax, bit for bit; its provisional points are
//! the argmax; with its defaults it jumps less; with 3D on, each picked candidate carries the
//! pointmap's position at it; and what it cannot do yet is refused.

mod common;

use std::sync::Arc;

use common::{clip, net, root};
use pointst3r::{
    Bundle, Decode, Network, PointTracker, Query, TrackerOptions, Tracks, ViterbiParams,
};

fn queries((w, h): (u32, u32)) -> Vec<Query> {
    let mut q = Vec::new();
    for (k, t) in [0usize, 0, 0, 5, 5, 11].iter().enumerate() {
        for j in 0..6 {
            q.push(Query {
                t: *t,
                x: w as f32 * (0.1 + 0.13 * j as f32),
                y: h as f32 * (0.15 + 0.12 * k as f32),
            });
        }
    }
    q
}

fn track(net: &Arc<Network>, frames: &[image::RgbImage], decode: Decode) -> Tracks {
    let size = frames[0].dimensions();
    let opts = TrackerOptions {
        decode,
        threads: 2,
        ..TrackerOptions::default()
    };
    let mut t = PointTracker::new(net.clone(), size, &queries(size), opts).unwrap();
    t.push_frames(frames).unwrap();
    t.tracks().unwrap()
}

/// Frame-to-frame steps longer than `px` over all queries (frames where the point is visible
/// in both).
fn long_steps(t: &Tracks, px: f32) -> usize {
    let mut n = 0;
    for i in 0..t.num_queries() {
        for f in 1..t.num_frames() {
            let (a, b) = (t.get(i, f - 1), t.get(i, f));
            if a.visible && b.visible && (a.x - b.x).hypot(a.y - b.y) > px {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn viterbi_with_one_candidate_is_the_argmax_and_defaults_jump_less() {
    let net = net();
    let frames = clip(16);
    let argmax = track(&net, &frames, Decode::Argmax);
    let one = track(
        &net,
        &frames,
        Decode::Viterbi(ViterbiParams {
            k: 1,
            ..Default::default()
        }),
    );
    let full = track(&net, &frames, Decode::Viterbi(ViterbiParams::default()));
    let mut moved = 0;
    for i in 0..argmax.num_queries() {
        for f in 0..argmax.num_frames() {
            let (a, b, c) = (argmax.get(i, f), one.get(i, f), full.get(i, f));
            // One candidate: the argmax's bits (the whole-map scores equal the top-k's).
            assert_eq!(a.x.to_bits(), b.x.to_bits(), "query {i} frame {f}");
            assert_eq!(a.y.to_bits(), b.y.to_bits(), "query {i} frame {f}");
            assert_eq!(a.score.to_bits(), b.score.to_bits());
            // Visibility is the head's call in both decoders.
            assert_eq!(a.visible, c.visible);
            assert!(c.x.is_finite() && c.y.is_finite());
            assert!(c.score <= a.score, "a pick never beats the argmax's score");
            moved += usize::from(a.x != c.x || a.y != c.y);
        }
    }
    let (w, _) = frames[0].dimensions();
    let jump = 40.0 * w as f32 / 256.0;
    let (ja, jv) = (long_steps(&argmax, jump), long_steps(&full, jump));
    eprintln!("points moved by the path: {moved}; steps over {jump} px: argmax {ja}, viterbi {jv}");
    assert!(moved > 0, "the path changed nothing");
    assert!(jv <= ja, "viterbi jumps more ({jv}) than the argmax ({ja})");
}

#[test]
fn viterbi_provisional_points_are_the_argmax() {
    let net = net();
    let frames = clip(6);
    let size = frames[0].dimensions();
    let q = queries(size);
    let mk = |decode| {
        let opts = TrackerOptions {
            decode,
            threads: 1,
            ..TrackerOptions::default()
        };
        PointTracker::new(net.clone(), size, &q, opts).unwrap()
    };
    let (mut a, mut v) = (
        mk(Decode::Argmax),
        mk(Decode::Viterbi(ViterbiParams::default())),
    );
    for f in &frames {
        let t = a.push_frame(f).unwrap();
        assert_eq!(v.push_frame(f).unwrap(), t);
        // Bits, not `==`: pending points are NaN.
        let bits = |r: &[pointst3r::TrackPoint]| {
            r.iter()
                .map(|p| (p.x.to_bits(), p.y.to_bits(), p.visible, p.score.to_bits()))
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(a.frame(t).unwrap()), bits(v.frame(t).unwrap()));
    }
}

#[test]
fn viterbi_3d_points_are_the_pointmap_at_the_picked_candidate() {
    let bundle = Bundle::open(root().join("models/pointst3r-small")).unwrap();
    let net = Arc::new(
        Network::load_with(
            &bundle,
            pointst3r::LoadOptions {
                pointmap: true,
                ..Default::default()
            },
        )
        .unwrap(),
    );
    let frames = clip(12);
    let size = frames[0].dimensions();
    let run = |decode| {
        let opts = TrackerOptions {
            decode,
            three_d: true,
            threads: 2,
            ..TrackerOptions::default()
        };
        let mut t = PointTracker::new(net.clone(), size, &queries(size), opts).unwrap();
        t.push_frames(&frames).unwrap();
        t.tracks().unwrap()
    };
    let argmax = run(Decode::Argmax);
    let one = run(Decode::Viterbi(ViterbiParams {
        k: 1,
        ..Default::default()
    }));
    // Peaks only: with `stay` a pick can be the query's own position in the argmax's pixel,
    // the same 3D point at another 2D position (checked below).
    let full = run(Decode::Viterbi(ViterbiParams {
        stay: false,
        ..Default::default()
    }));
    let stay = run(Decode::Viterbi(ViterbiParams::default()));
    for i in 0..stay.num_queries() {
        for f in 0..stay.num_frames() {
            let (a, c) = (argmax.get(i, f), stay.get(i, f));
            assert!(c.xyz.iter().all(|v| v.is_finite()), "query {i} frame {f}");
            if a.x == c.x && a.y == c.y {
                assert_eq!(a.xyz.map(f32::to_bits), c.xyz.map(f32::to_bits));
            }
        }
    }
    let (mut same, mut moved) = (0, 0);
    for i in 0..argmax.num_queries() {
        for f in 0..argmax.num_frames() {
            let (a, b, c) = (argmax.get(i, f), one.get(i, f), full.get(i, f));
            let bits = |p: &pointst3r::TrackPoint| p.xyz.map(f32::to_bits);
            assert!(a.xyz.iter().all(|v| v.is_finite()), "query {i} frame {f}");
            // One candidate: the argmax's 3D bits too.
            assert_eq!(bits(&a), bits(&b), "query {i} frame {f}");
            assert!(c.xyz.iter().all(|v| v.is_finite()));
            // Where the path keeps the argmax's pixel it keeps its 3D point; elsewhere the
            // 3D point moves with the pick (the query frame's own point is the same in all).
            if a.x == c.x && a.y == c.y {
                assert_eq!(bits(&a), bits(&c), "query {i} frame {f}");
                same += 1;
            } else {
                assert_ne!(bits(&a), bits(&c), "query {i} frame {f}");
                moved += 1;
            }
        }
    }
    eprintln!("3D points kept {same}, moved with the path {moved}");
    assert!(moved > 0 && same > 0);
}

#[test]
fn viterbi_refuses_what_it_cannot_do_yet() {
    let net = net();
    let size = (256, 192);
    let q = [Query {
        t: 0,
        x: 10.0,
        y: 10.0,
    }];
    let v = Decode::Viterbi(ViterbiParams::default());
    let err = |opts: TrackerOptions| {
        PointTracker::new(net.clone(), size, &q, opts)
            .err()
            .expect("refused")
            .to_string()
    };
    let e = err(TrackerOptions {
        decode: v,
        history: Some(8),
        ..TrackerOptions::default()
    });
    assert!(e.contains("history"), "{e}");
    let bad = Decode::Viterbi(ViterbiParams {
        sigma: -1.0,
        ..Default::default()
    });
    let e = err(TrackerOptions {
        decode: bad,
        ..TrackerOptions::default()
    });
    assert!(e.contains("sigma"), "{e}");
}

fn lagged(
    net: &Arc<Network>,
    frames: &[image::RgbImage],
    lag: usize,
    history: Option<usize>,
) -> (Vec<Vec<pointst3r::TrackPoint>>, PointTracker) {
    let size = frames[0].dimensions();
    let opts = TrackerOptions {
        decode: Decode::Viterbi(ViterbiParams::default()),
        lag: Some(lag),
        history,
        threads: 2,
        ..TrackerOptions::default()
    };
    let mut t = PointTracker::new(net.clone(), size, &queries(size), opts).unwrap();
    // What a streaming reader sees: each frame's points as they stand after every push.
    let mut seen = Vec::new();
    for f in frames {
        let i = t.push_frame(f).unwrap();
        seen.push(t.frame(i - i.min(lag)).unwrap().to_vec());
    }
    (seen, t)
}

#[test]
fn fixed_lag_viterbi_is_final_after_the_lag_and_offline_with_a_long_lag() {
    let net = net();
    let frames = clip(16);
    let offline = track(&net, &frames, Decode::Viterbi(ViterbiParams::default()));
    let argmax = track(&net, &frames, Decode::Argmax);
    let bits =
        |p: &pointst3r::TrackPoint| (p.x.to_bits(), p.y.to_bits(), p.visible, p.score.to_bits());
    // A lag longer than the video: nothing is final before the end, and the end is the
    // offline path exactly (same recurrence, same ties).
    let (_, long) = lagged(&net, &frames, 64, None);
    let long = long.tracks().unwrap();
    for i in 0..offline.num_queries() {
        for f in 0..offline.num_frames() {
            assert_eq!(
                bits(&long.get(i, f)),
                bits(&offline.get(i, f)),
                "query {i} frame {f}"
            );
        }
    }
    // Lag 4: the frame 4 behind the newest is final when read, and stays so to the end.
    let lag = 4;
    let (seen, t) = lagged(&net, &frames, lag, None);
    let end = t.tracks().unwrap();
    // Every frame's points are kept, but only the candidates the lag can still read: the
    // newest lag + 1 frames' (memory bounded by the lag, not by the stream's length).
    assert_eq!(t.first_kept_candidates(), frames.len() - (lag + 1));
    let e = match t.tracks_decoded_lag(&ViterbiParams::default(), lag) {
        Ok(_) => panic!("the dropped candidates cannot be decoded again"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("dropped"), "{e}");
    let (mut differs_from_argmax, mut differs_from_offline) = (0, 0);
    for (newest, row) in seen.iter().enumerate() {
        let f = newest - newest.min(lag);
        for (i, p) in row.iter().enumerate() {
            // Queries starting at frame 11 are pending until it arrives.
            if p.is_pending() {
                continue;
            }
            assert_eq!(bits(p), bits(&end.get(i, f)), "query {i} frame {f}");
        }
    }
    for i in 0..end.num_queries() {
        for f in 0..end.num_frames() {
            differs_from_argmax += usize::from(bits(&end.get(i, f)) != bits(&argmax.get(i, f)));
            differs_from_offline += usize::from(bits(&end.get(i, f)) != bits(&offline.get(i, f)));
        }
    }
    eprintln!("lag {lag}: points unlike the argmax {differs_from_argmax}, unlike offline {differs_from_offline}");
    assert!(differs_from_argmax > 0, "the lagged path changed nothing");
    // A bounded history streams the same points with flat memory.
    let (seen_h, t_h) = lagged(&net, &frames, lag, Some(lag + 2));
    assert!(t_h.first_kept_frame() > 0);
    for (a, b) in seen.iter().zip(&seen_h) {
        assert_eq!(
            a.iter().map(bits).collect::<Vec<_>>(),
            b.iter().map(bits).collect::<Vec<_>>()
        );
    }
}

#[test]
fn lag_needs_viterbi_and_a_long_enough_history() {
    let net = net();
    let size = (256, 192);
    let q = [Query {
        t: 0,
        x: 10.0,
        y: 10.0,
    }];
    let err = |opts: TrackerOptions| {
        PointTracker::new(net.clone(), size, &q, opts)
            .err()
            .expect("refused")
            .to_string()
    };
    let e = err(TrackerOptions {
        lag: Some(2),
        ..TrackerOptions::default()
    });
    assert!(e.contains("Viterbi"), "{e}");
    let e = err(TrackerOptions {
        decode: Decode::Viterbi(ViterbiParams::default()),
        lag: Some(4),
        history: Some(4),
        ..TrackerOptions::default()
    });
    assert!(e.contains("history 4") && e.contains("lag 4"), "{e}");
}

#[test]
fn lag_decoded_from_kept_candidates_equals_the_stream() {
    let net = net();
    let frames = clip(12);
    let size = frames[0].dimensions();
    let opts = TrackerOptions {
        decode: Decode::Viterbi(ViterbiParams::default()),
        threads: 2,
        ..TrackerOptions::default()
    };
    let mut offline = PointTracker::new(net.clone(), size, &queries(size), opts).unwrap();
    offline.push_frames(&frames).unwrap();
    for lag in [0usize, 3] {
        let (_, streamed) = lagged(&net, &frames, lag, None);
        let (a, b) = (
            streamed.tracks().unwrap(),
            offline
                .tracks_decoded_lag(&ViterbiParams::default(), lag)
                .unwrap(),
        );
        for i in 0..a.num_queries() {
            for f in 0..a.num_frames() {
                let (p, q) = (a.get(i, f), b.get(i, f));
                assert_eq!(
                    (p.x.to_bits(), p.y.to_bits(), p.score.to_bits()),
                    (q.x.to_bits(), q.y.to_bits(), q.score.to_bits()),
                    "lag {lag} query {i} frame {f}"
                );
            }
        }
    }
}

/// With `stay` the query's own position (as given) is a candidate in every frame: with the
/// appearance cost all but off (a huge temperature) and a tiny motion scale the path takes the
/// candidate nearest the query, which is then the query itself in every frame, to the bit;
/// without it the nearest peak, which for most points is not. Slot 0 stays the argmax, so the
/// provisional points do not change.
#[test]
fn stay_puts_the_query_among_every_frames_candidates() {
    let net = net();
    let frames = clip(12);
    let size = frames[0].dimensions();
    let q = queries(size);
    let run = |stay: bool| {
        let p = ViterbiParams {
            temperature: 1e9,
            sigma: 0.01,
            stay,
            ..Default::default()
        };
        let opts = TrackerOptions {
            decode: Decode::Viterbi(p),
            threads: 2,
            ..TrackerOptions::default()
        };
        let mut t = PointTracker::new(net.clone(), size, &q, opts).unwrap();
        t.push_frames(&frames).unwrap();
        // Candidates made without (with) the query's position cannot be decoded with (without).
        let other = Decode::Viterbi(ViterbiParams { stay: !stay, ..p });
        let e = t.tracks_decoded(&other).unwrap_err().to_string();
        assert!(e.contains("stay"), "{e}");
        let provisional: Vec<Vec<(f32, f32)>> = (0..frames.len())
            .map(|f| t.frame(f).unwrap().iter().map(|p| (p.x, p.y)).collect())
            .collect();
        (t.tracks().unwrap(), provisional)
    };
    let ((plain, prov_plain), (stay, prov_stay)) = (run(false), run(true));
    assert_eq!(
        prov_plain, prov_stay,
        "stay changed the provisional (argmax) points"
    );
    let mut off = 0;
    for (i, qi) in q.iter().enumerate() {
        for f in 0..stay.num_frames() {
            let s = stay.get(i, f);
            assert_eq!((s.x, s.y), (qi.x, qi.y), "query {i} frame {f}");
            let p = plain.get(i, f);
            off += usize::from(f != qi.t && (p.x, p.y) != (qi.x, qi.y));
        }
    }
    assert!(
        off > q.len(),
        "without stay only {off} points sat exactly on their query"
    );
}
