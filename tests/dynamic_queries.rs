//! Queries that come and go while streaming (`PointTracker::add_queries` /
//! `remove_queries`), on the committed model and the bundled clip: an added query's points
//! equal batch tracking of the same query over the frames it was tracked in (back through the
//! lookback, forward from its frame), bit for bit, with the argmax, the offline Viterbi decoder
//! and the fixed-lag one; a removed query's points up to its removal equal the batch ones (with
//! the Viterbi decoder: the batch path over the frames seen); freed slots are reused, so churn
//! does not grow the buffers; bad calls are refused by name and change nothing.

mod common;

use std::sync::Arc;

use common::{clip, net};
use pointst3r::{
    Decode, Network, PointTracker, Query, TrackPoint, TrackerOptions, Tracks, ViterbiParams,
};

/// `count` points spread over the frame, row `row` of a grid.
fn points((w, h): (u32, u32), row: usize, count: usize) -> Vec<(f32, f32)> {
    (0..count)
        .map(|j| {
            (
                w as f32 * (0.12 + 0.15 * j as f32),
                h as f32 * (0.2 + 0.17 * row as f32),
            )
        })
        .collect()
}

fn at(t: usize, pts: &[(f32, f32)]) -> Vec<Query> {
    pts.iter().map(|&(x, y)| Query { t, x, y }).collect()
}

fn bits(p: &TrackPoint) -> (u32, u32, bool, u32) {
    (p.x.to_bits(), p.y.to_bits(), p.visible, p.score.to_bits())
}

fn batch(
    net: &Arc<Network>,
    frames: &[image::RgbImage],
    q: &[Query],
    opts: TrackerOptions,
) -> Tracks {
    let mut t = PointTracker::new(net.clone(), frames[0].dimensions(), q, opts).unwrap();
    t.push_frames(frames).unwrap();
    t.tracks().unwrap()
}

fn opts(decode: Decode, lag: Option<usize>, lookback: Option<usize>) -> TrackerOptions {
    TrackerOptions {
        decode,
        lag,
        lookback,
        threads: 2,
        ..TrackerOptions::default()
    }
}

/// Slot `slot` of `got` equals query `row` of `want` on `frames`, and is PENDING elsewhere
/// (`pending`).
fn same(got: &Tracks, slot: usize, want: &Tracks, row: usize, frames: std::ops::Range<usize>) {
    for t in 0..got.num_frames() {
        let g = got.get(slot, t);
        if frames.contains(&t) {
            assert_eq!(bits(&g), bits(&want.get(row, t)), "slot {slot} frame {t}");
        } else {
            assert!(g.is_pending(), "slot {slot} frame {t}: {g:?}");
        }
    }
}

/// Up front: A (frame 0); after frame 5: B added (lookback 3: back to frame 2); after frame 7:
/// A[1] and A[2] removed, then C added at frame 7 into their slots.
fn scenario(decode: Decode, lag: Option<usize>) {
    let net = net();
    let frames = clip(11);
    let size = frames[0].dimensions();
    let (a, c) = (points(size, 0, 4), points(size, 4, 2));
    // Enough added points that some backward Viterbi picks differ from the argmax.
    let b: Vec<(f32, f32)> = [1, 2, 3].iter().flat_map(|&r| points(size, r, 6)).collect();
    let o = opts(decode, lag, Some(3));
    let mut s = PointTracker::new(net.clone(), size, &at(0, &a), o).unwrap();
    let mut slots_b = Vec::new();
    let mut slots_c = Vec::new();
    for (t, f) in frames.iter().enumerate() {
        s.push_frame(f).unwrap();
        if t == 5 {
            slots_b = s.add_queries(&b).unwrap();
            assert_eq!(slots_b, (4..22).collect::<Vec<_>>());
            assert_eq!(
                s.query(5),
                Some(Query {
                    t: 5,
                    x: b[1].0,
                    y: b[1].1
                })
            );
        }
        if t == 7 {
            s.remove_queries(&[2, 1]).unwrap();
            assert_eq!((s.query(1), s.live_queries()), (None, 20));
            slots_c = s.add_queries(&c).unwrap();
            assert_eq!(slots_c, [1, 2], "freed slots reused, lowest first");
            assert_eq!(s.num_queries(), 22);
        }
        // Tokens: the query frames' and the newest lookback + 1 frames'.
        assert!(s.kept_tokens() <= 3 + 4, "{}", s.kept_tokens());
    }
    let got = s.tracks().unwrap();
    let n = frames.len();
    // A[0], A[3]: as batch tracking of A.
    let want_a = batch(&net, &frames, &at(0, &a), opts(decode, lag, None));
    same(&got, 0, &want_a, 0, 0..n);
    same(&got, 3, &want_a, 3, 0..n);
    // B: added at frame 5, back to frame 2 (the lookback); C: added at frame 7 into A[1]'s and
    // A[2]'s slots, back to frame 4 (A's old points there gone).
    let check = Added {
        got: &got,
        net: &net,
        frames: &frames,
        opts: opts(decode, lag, None),
    };
    check.added(&slots_b, &b, 5, 2);
    check.added(&slots_c, &c, 7, 4);
}

/// What a stream's tracks are checked against.
struct Added<'a> {
    got: &'a Tracks,
    net: &'a Arc<Network>,
    frames: &'a [image::RgbImage],
    opts: TrackerOptions,
}

impl Added<'_> {
    /// The queries at `pts` added in `slots` at frame `q`, tracked back to frame `since`:
    /// pending before `since`, and from there as batch tracking of the video that starts at
    /// `since` (for the argmax that is the whole video's; for the Viterbi decoder the backward
    /// chains end where the lookback does).
    fn added(&self, slots: &[usize], pts: &[(f32, f32)], q: usize, since: usize) {
        let want = batch(
            self.net,
            &self.frames[since..],
            &at(q - since, pts),
            self.opts,
        );
        for (k, &slot) in slots.iter().enumerate() {
            for t in 0..self.frames.len() {
                let g = self.got.get(slot, t);
                if t < since {
                    assert!(g.is_pending(), "slot {slot} frame {t}");
                } else {
                    let w = want.get(k, t - since);
                    assert_eq!(bits(&g), bits(&w), "slot {slot} frame {t}");
                }
            }
        }
    }
}

#[test]
fn added_and_removed_queries_match_batch_tracking_argmax() {
    scenario(Decode::Argmax, None);
}

#[test]
fn added_and_removed_queries_match_batch_tracking_viterbi() {
    scenario(Decode::Viterbi(ViterbiParams::default()), None);
    scenario(Decode::Viterbi(ViterbiParams::default()), Some(2));
}

/// A removed query's points up to its removal: the argmax ones as batch tracking's; the Viterbi
/// path (offline, or the lag's tail) as batch tracking of the frames seen by then.
#[test]
fn removed_queries_keep_their_points_up_to_the_removal() {
    let net = net();
    let frames = clip(9);
    let size = frames[0].dimensions();
    let a = at(0, &points(size, 0, 3));
    for (decode, lag) in [
        (Decode::Argmax, None),
        (Decode::Viterbi(ViterbiParams::default()), None),
        (Decode::Viterbi(ViterbiParams::default()), Some(3)),
    ] {
        let mut s = PointTracker::new(net.clone(), size, &a, opts(decode, lag, None)).unwrap();
        for (t, f) in frames.iter().enumerate() {
            s.push_frame(f).unwrap();
            if t == 5 {
                s.remove_queries(&[1]).unwrap();
            }
        }
        let got = s.tracks().unwrap();
        let seen = batch(&net, &frames[..6], &a, opts(decode, lag, None));
        let all = batch(&net, &frames, &a, opts(decode, lag, None));
        same(&got, 1, &seen, 1, 0..6);
        if matches!(decode, Decode::Argmax) {
            same(&got, 1, &all, 1, 0..6);
        }
        same(&got, 0, &all, 0, 0..frames.len());
        same(&got, 2, &all, 2, 0..frames.len());
    }
}

/// Queries given before any frame, into a tracker made with none, are frame-0 queries; churn
/// with a bounded history keeps the slots, tokens and points bounded.
#[test]
fn churn_reuses_slots_and_stays_bounded() {
    let net = net();
    let frames = clip(12);
    let size = frames[0].dimensions();
    let o = TrackerOptions {
        history: Some(3),
        ..opts(Decode::Argmax, None, Some(1))
    };
    let mut s = PointTracker::new(net.clone(), size, &[], o).unwrap();
    let first = s.add_queries(&points(size, 0, 2)).unwrap();
    assert_eq!(first, [0, 1]);
    let mut prev: Vec<usize> = first;
    for (t, f) in frames.iter().enumerate() {
        s.push_frame(f).unwrap();
        if t == 0 {
            // The frame-0 queries got their own point.
            assert_eq!(s.frame(0).unwrap()[0].x, points(size, 0, 2)[0].0);
        }
        if t >= 2 {
            s.remove_queries(&prev).unwrap();
            prev = s.add_queries(&points(size, t % 3, 2)).unwrap();
            assert_eq!(prev, [0, 1]);
        }
        assert!(
            s.num_queries() == 2 && s.kept_tokens() <= 3,
            "frame {t}: {}",
            s.kept_tokens()
        );
        let p = s.frame(t).unwrap();
        assert!(p.iter().all(|p| !p.is_pending()), "frame {t}: {p:?}");
    }
    // The last pair, added at frame 11, was tracked back one frame (lookback 1).
    let p10 = s.frame(10).unwrap();
    assert!(p10.iter().all(|p| !p.is_pending()));
    assert!(s.frame(11).unwrap()[0].visible);
}

#[test]
fn bad_calls_are_refused_and_change_nothing() {
    let net = net();
    let frames = clip(3);
    let size = frames[0].dimensions();
    let a = at(0, &points(size, 0, 2));
    // Without a lookback the newest frame's tokens go once every query frame has arrived.
    let mut s = PointTracker::new(net.clone(), size, &a, opts(Decode::Argmax, None, None)).unwrap();
    s.push_frames(&frames).unwrap();
    let e = s.add_queries(&[(10.0, 10.0)]).unwrap_err().to_string();
    assert!(e.contains("lookback") && e.contains("frame 2"), "{e}");
    let mut s =
        PointTracker::new(net.clone(), size, &a, opts(Decode::Argmax, None, Some(0))).unwrap();
    s.push_frames(&frames).unwrap();
    let e = s
        .add_queries(&[(10.0, 10.0), (f32::NAN, 3.0)])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("added query 1") && e.contains("not finite"),
        "{e}"
    );
    let e = s
        .add_queries(&[(size.0 as f32 + 1.0, 3.0)])
        .unwrap_err()
        .to_string();
    assert!(e.contains("outside"), "{e}");
    assert_eq!((s.num_queries(), s.live_queries()), (2, 2));
    let e = s.remove_queries(&[0, 0]).unwrap_err().to_string();
    assert!(e.contains("twice"), "{e}");
    let e = s.remove_queries(&[5]).unwrap_err().to_string();
    assert!(e.contains("slot 5"), "{e}");
    assert_eq!(s.live_queries(), 2);
    s.remove_queries(&[1]).unwrap();
    let e = s.remove_queries(&[1]).unwrap_err().to_string();
    assert!(e.contains("slot 1 holds no live query"), "{e}");
    // Lookback 0: an added query starts at the newest frame, nothing before it.
    let slots = s.add_queries(&[(40.0, 30.0)]).unwrap();
    assert_eq!(slots, [1]);
    assert!(s.frame(1).unwrap()[1].is_pending());
    assert_eq!(s.frame(2).unwrap()[1].x, 40.0);
    assert!(s.add_queries(&[]).unwrap().is_empty());
}
