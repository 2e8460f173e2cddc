//! The C API from Rust: padded rows track like packed ones, and every bad argument is a status
//! and a message, never a crash.

use std::ffi::{CStr, CString};
use std::path::Path;
use std::ptr::{null, null_mut};

use pointst3r_c::*;

fn last() -> String {
    // SAFETY: pt3_last_error returns a valid NUL-terminated string.
    unsafe { CStr::from_ptr(pt3_last_error()) }
        .to_string_lossy()
        .into_owned()
}

fn frame(t: usize) -> (Vec<u8>, u32, u32) {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../assets/clip/{t:05}.jpg"));
    let c = CString::new(p.to_str().unwrap()).unwrap();
    let (mut buf, mut w, mut h) = (null_mut(), 0u32, 0u32);
    // SAFETY: valid out-pointers; the buffer is copied then freed with its dimensions.
    unsafe {
        assert_eq!(
            pt3_image_read(c.as_ptr(), &mut buf, &mut w, &mut h),
            PT3_OK,
            "{}",
            last()
        );
        let v = std::slice::from_raw_parts(buf, (w * h * 3) as usize).to_vec();
        pt3_image_free(buf, w, h);
        (v, w, h)
    }
}

const NAN_POINT: Pt3Point = Pt3Point {
    x: f32::NAN,
    y: f32::NAN,
    visible: -1,
    score: f32::NAN,
    xyz: [f32::NAN; 3],
};

#[test]
fn padded_rows_equal_packed_rows_and_bad_calls_are_refused() {
    let frames: Vec<_> = (0..3).map(frame).collect();
    let (w, h) = (frames[0].1, frames[0].2);
    assert_eq!((w, h), (512, 384));
    // SAFETY: every pointer below is valid for what the header says each call reads/writes.
    unsafe {
        let mut model = null_mut();
        assert_eq!(
            pt3_model_open(null(), null(), 0, &mut model),
            PT3_OK,
            "{}",
            last()
        );
        let (mut iw, mut ih) = (0, 0);
        assert_eq!(pt3_model_input_size(model, &mut iw, &mut ih), PT3_OK);
        assert_eq!((iw, ih), (256, 192));
        // Query 1 starts in frame 1: frame 0's point for it is filled in when frame 1 arrives.
        let q = [0.0f32, 489.6, 93.1, 1.0, 355.7, 344.7];
        let (mut packed, mut padded) = (null_mut(), null_mut());
        assert_eq!(
            pt3_tracker_new(model, w, h, q.as_ptr(), 2, 1, 0, &mut packed),
            PT3_OK
        );
        assert_eq!(
            pt3_tracker_new(model, w, h, q.as_ptr(), 2, 2, 0, &mut padded),
            PT3_OK
        );
        // The model may be freed while trackers use it.
        pt3_model_free(model);
        let stride = w as usize * 3 + 7;
        let mut pts = [NAN_POINT; 2];
        for (t, (rgb, _, _)) in frames.iter().enumerate() {
            let mut idx = usize::MAX;
            assert_eq!(
                pt3_tracker_push_frame(packed, rgb.as_ptr(), w, h, w as usize * 3, &mut idx),
                PT3_OK,
                "{}",
                last()
            );
            assert_eq!(idx, t);
            let mut buf = vec![0xAAu8; stride * h as usize];
            for y in 0..h as usize {
                buf[y * stride..y * stride + w as usize * 3]
                    .copy_from_slice(&rgb[y * w as usize * 3..(y + 1) * w as usize * 3]);
            }
            assert_eq!(
                pt3_tracker_push_frame(padded, buf.as_ptr(), w, h, stride, null_mut()),
                PT3_OK
            );
            assert_eq!(
                pt3_tracker_points(packed, PT3_LATEST, pts.as_mut_ptr(), 2),
                PT3_OK
            );
            if t == 0 {
                assert_eq!((pts[0].x, pts[0].y, pts[0].visible), (489.6, 93.1, 1));
                assert!(pts[1].x.is_nan(), "query 1's frame has not arrived");
            }
        }
        assert_eq!(pt3_tracker_num_frames(packed), 3);
        assert_eq!(pt3_tracker_num_queries(packed), 2);
        let (mut a, mut b) = ([NAN_POINT; 2], [NAN_POINT; 2]);
        for t in 0..3 {
            assert_eq!(pt3_tracker_points(packed, t, a.as_mut_ptr(), 2), PT3_OK);
            assert_eq!(pt3_tracker_points(padded, t, b.as_mut_ptr(), 2), PT3_OK);
            for (p, r) in a.iter().zip(&b) {
                assert!(!p.x.is_nan(), "frame {t} has every point after frame 1");
                assert_eq!(
                    (p.x, p.y, p.visible, p.score),
                    (r.x, r.y, r.visible, r.score)
                );
            }
        }
        // Tracked back: query 1 in frame 0 was computed, and it is not the query point.
        assert_eq!(pt3_tracker_points(packed, 0, a.as_mut_ptr(), 2), PT3_OK);
        assert!(a[1].score < 1.0);

        // Bad calls: status, message, nothing written.
        let rgb = &frames[0].0;
        assert_eq!(
            pt3_tracker_push_frame(packed, rgb.as_ptr(), w - 1, h, w as usize * 3, null_mut()),
            PT3_ERR_INVALID
        );
        assert!(last().contains("created for 512x384"), "{}", last());
        assert_eq!(
            pt3_tracker_push_frame(packed, rgb.as_ptr(), w, h, 10, null_mut()),
            PT3_ERR_INVALID
        );
        assert!(last().contains("stride 10"), "{}", last());
        assert_eq!(
            pt3_tracker_push_frame(packed, null(), w, h, w as usize * 3, null_mut()),
            PT3_ERR_NULL
        );
        let mut one = [NAN_POINT; 1];
        assert_eq!(
            pt3_tracker_points(packed, 0, one.as_mut_ptr(), 1),
            PT3_ERR_BUFFER
        );
        assert!(one[0].x.is_nan());
        assert_eq!(
            pt3_tracker_points(packed, 3, a.as_mut_ptr(), 2),
            PT3_ERR_INVALID
        );
        assert!(last().contains("frame 3 has not been pushed"), "{}", last());
        assert_eq!(pt3_tracker_points(packed, 0, null_mut(), 2), PT3_ERR_NULL);

        // History: keep one frame (to two) of points; older frames are refused by name.
        assert_eq!(pt3_tracker_set_history(null_mut(), 1), PT3_ERR_NULL);
        assert_eq!(pt3_tracker_set_history(packed, 1), PT3_OK);
        assert_eq!(
            pt3_tracker_push_frame(packed, rgb.as_ptr(), w, h, w as usize * 3, null_mut()),
            PT3_OK
        );
        assert_eq!(
            pt3_tracker_points(packed, 0, a.as_mut_ptr(), 2),
            PT3_ERR_INVALID
        );
        assert!(
            last().contains("frame 0's points were dropped"),
            "{}",
            last()
        );
        assert_eq!(
            pt3_tracker_points(packed, PT3_LATEST, a.as_mut_ptr(), 2),
            PT3_OK
        );
        assert!(!a[0].x.is_nan() && !a[1].x.is_nan());
        pt3_tracker_free(packed);
        pt3_tracker_free(padded);

        // Queries: outside the frame, not finite, fractional frame index, none.
        let mut model = null_mut();
        assert_eq!(
            pt3_model_open(null(), c"int8".as_ptr(), 0, &mut model),
            PT3_OK
        );
        let mut t = null_mut();
        for (q, msg) in [
            ([0.0f32, 600.0, 10.0], "outside the 512x384 frame"),
            ([0.0, f32::NAN, 10.0], "not finite"),
            ([0.5, 1.0, 1.0], "not a whole number"),
            ([-1.0, 1.0, 1.0], "not a whole number"),
        ] {
            assert_eq!(
                pt3_tracker_new(model, w, h, q.as_ptr(), 1, 0, 0, &mut t),
                PT3_ERR_INVALID
            );
            assert!(last().contains(msg), "{msg}: {}", last());
            assert!(t.is_null());
        }
        // No queries: a stream to add them to later.
        assert_eq!(
            pt3_tracker_new(model, w, h, null(), 0, 0, 0, &mut t),
            PT3_OK,
            "{}",
            last()
        );
        assert_eq!(pt3_tracker_num_queries(t), 0);
        pt3_tracker_free(t);
        t = null_mut();
        assert_eq!(
            pt3_tracker_new(model, 0, h, q.as_ptr(), 1, 0, 0, &mut t),
            PT3_ERR_INVALID
        );
        // 3D needs a model opened with 3D.
        assert_eq!(
            pt3_tracker_new(model, w, h, q.as_ptr(), 1, 0, 1, &mut t),
            PT3_ERR_INVALID
        );
        assert!(last().contains("pointmap"), "{}", last());
        pt3_model_free(model);
        // A corrupt bundle: named, a format error.
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("model.json"), "{not json").unwrap();
        let p = CString::new(dir.path().to_str().unwrap()).unwrap();
        assert_eq!(
            pt3_model_open(p.as_ptr(), null(), 0, &mut model),
            PT3_ERR_FORMAT
        );
        assert!(last().contains("model.json"), "{}", last());
        assert!(model.is_null());
    }
}

#[test]
fn viterbi_tracker_gives_provisional_points_then_the_library_path() {
    use pointst3r::{Bundle, Decode, Network, PointTracker, Query, TrackerOptions, ViterbiParams};
    let frames: Vec<_> = (0..6).map(frame).collect();
    let (w, h) = (frames[0].1, frames[0].2);
    let q = [
        0.0f32, 489.6, 93.1, 0.0, 120.0, 300.0, 2.0, 355.7, 344.7, 0.0, 250.0, 200.0,
    ];
    let n = q.len() / 3;
    // The library's own decoding of the same queries, argmax and path.
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let net = std::sync::Arc::new(
        Network::load(&Bundle::open(root.join("models/pointst3r-small")).unwrap()).unwrap(),
    );
    let queries: Vec<Query> = q
        .chunks(3)
        .map(|r| Query {
            t: r[0] as usize,
            x: r[1],
            y: r[2],
        })
        .collect();
    let imgs: Vec<image::RgbImage> = frames
        .iter()
        .map(|(v, w, h)| image::RgbImage::from_raw(*w, *h, v.clone()).unwrap())
        .collect();
    let lib_lag = |decode, lag| {
        let opts = TrackerOptions {
            decode,
            lag,
            threads: 1,
            ..TrackerOptions::default()
        };
        let mut t = PointTracker::new(net.clone(), (w, h), &queries, opts).unwrap();
        t.push_frames(&imgs).unwrap();
        t.tracks().unwrap()
    };
    let lib = |decode| lib_lag(decode, None);
    let lagged = lib_lag(Decode::Viterbi(ViterbiParams::default()), Some(2));
    let (argmax, path) = (
        lib(Decode::Argmax),
        lib(Decode::Viterbi(ViterbiParams::default())),
    );
    // SAFETY: every pointer below is valid for what the header says each call reads/writes.
    unsafe {
        let mut model = null_mut();
        assert_eq!(pt3_model_open(null(), null(), 0, &mut model), PT3_OK);
        let mut v = Pt3Viterbi {
            k: 0,
            sigma: 0.0,
            cap: 0.0,
            temperature: 0.0,
            lag: 7,
            occluded_motion: -1.0,
            stay: 7,
        };
        assert_eq!(pt3_viterbi_defaults(&mut v), PT3_OK);
        assert_eq!(v.k as usize, ViterbiParams::default().k);
        assert_eq!(v.occluded_motion, ViterbiParams::default().occluded_motion);
        assert_eq!(v.stay != 0, ViterbiParams::default().stay);
        assert_eq!(
            v.stay, 1,
            "the query's position among the candidates by default"
        );
        assert_eq!(v.lag, -1, "offline by default");
        let mut t = null_mut();
        assert_eq!(
            pt3_tracker_new_viterbi(model, w, h, q.as_ptr(), n, 1, 0, &v, &mut t),
            PT3_OK,
            "{}",
            last()
        );
        let mut pts = vec![NAN_POINT; n];
        for (rgb, _, _) in &frames {
            assert_eq!(
                pt3_tracker_push_frame(t, rgb.as_ptr(), w, h, w as usize * 3, null_mut()),
                PT3_OK
            );
        }
        let read = |t: *mut Pt3Tracker, f: usize, pts: &mut Vec<Pt3Point>| {
            assert_eq!(pt3_tracker_points(t, f, pts.as_mut_ptr(), n), PT3_OK);
        };
        // Before decoding: the provisional points are the argmax's.
        for f in 0..frames.len() {
            read(t, f, &mut pts);
            for (i, p) in pts.iter().enumerate() {
                assert_eq!((p.x, p.y), (argmax.get(i, f).x, argmax.get(i, f).y));
            }
        }
        assert_eq!(pt3_tracker_decode(t), PT3_OK, "{}", last());
        let mut moved = 0;
        for f in 0..frames.len() {
            read(t, f, &mut pts);
            for (i, p) in pts.iter().enumerate() {
                let want = path.get(i, f);
                assert_eq!((p.x, p.y, p.visible != 0), (want.x, want.y, want.visible));
                moved += usize::from((p.x, p.y) != (argmax.get(i, f).x, argmax.get(i, f).y));
            }
        }
        eprintln!("points the path moved: {moved}");
        // A tracker made with `params`, fed every frame and decoded, whose points must be
        // `want`'s.
        let decoded_as =
            |params: &Pt3Viterbi, want: &pointst3r::Tracks, pts: &mut Vec<Pt3Point>| {
                let mut t = null_mut();
                assert_eq!(
                    pt3_tracker_new_viterbi(model, w, h, q.as_ptr(), n, 1, 0, params, &mut t),
                    PT3_OK
                );
                for (rgb, _, _) in &frames {
                    assert_eq!(
                        pt3_tracker_push_frame(t, rgb.as_ptr(), w, h, w as usize * 3, null_mut()),
                        PT3_OK
                    );
                }
                assert_eq!(pt3_tracker_decode(t), PT3_OK, "{}", last());
                for f in 0..frames.len() {
                    read(t, f, pts);
                    for (i, p) in pts.iter().enumerate() {
                        assert_eq!((p.x, p.y), (want.get(i, f).x, want.get(i, f).y));
                    }
                }
                pt3_tracker_free(t);
            };
        // stay 0: the library's decoding over the map's peaks alone.
        let plain = lib(Decode::Viterbi(ViterbiParams {
            stay: false,
            ..ViterbiParams::default()
        }));
        decoded_as(&Pt3Viterbi { stay: 0, ..v }, &plain, &mut pts);
        // Bad calls.
        let mut other = null_mut();
        assert_eq!(
            pt3_tracker_new(model, w, h, q.as_ptr(), n, 1, 0, &mut other),
            PT3_OK
        );
        assert_eq!(pt3_tracker_decode(other), PT3_ERR_INVALID);
        assert!(last().contains("pt3_tracker_new_viterbi"), "{}", last());
        let bad = Pt3Viterbi { k: 0, ..v };
        let mut none = null_mut();
        assert_eq!(
            pt3_tracker_new_viterbi(model, w, h, q.as_ptr(), n, 1, 0, &bad, &mut none),
            PT3_ERR_INVALID
        );
        assert!(last().contains("viterbi k 0"), "{}", last());
        assert!(none.is_null());
        let bad = Pt3Viterbi {
            occluded_motion: 2.0,
            ..v
        };
        assert_eq!(
            pt3_tracker_new_viterbi(model, w, h, q.as_ptr(), n, 1, 0, &bad, &mut none),
            PT3_ERR_INVALID
        );
        assert!(last().contains("occluded motion 2"), "{}", last());
        assert!(none.is_null());
        assert_eq!(
            pt3_tracker_new_viterbi(model, w, h, q.as_ptr(), n, 1, 0, null(), &mut none),
            PT3_ERR_NULL
        );
        assert_eq!(pt3_tracker_decode(null_mut()), PT3_ERR_NULL);
        // Streaming with a lag of 2 frames: the same points as the library's.
        decoded_as(&Pt3Viterbi { lag: 2, ..v }, &lagged, &mut pts);
        pt3_tracker_free(other);
        pt3_tracker_free(t);
        pt3_model_free(model);
    }
}

#[test]
fn queries_added_and_removed_while_streaming() {
    let frames: Vec<_> = (0..4).map(frame).collect();
    let (w, h) = (frames[0].1, frames[0].2);
    // SAFETY: every pointer below is valid for what the header says each call reads/writes.
    unsafe {
        let mut model = null_mut();
        assert_eq!(
            pt3_model_open(null(), null(), 0, &mut model),
            PT3_OK,
            "{}",
            last()
        );
        let (mut s, mut batch) = (null_mut(), null_mut());
        let q0 = [0.0f32, 489.6, 93.1];
        assert_eq!(
            pt3_tracker_new(model, w, h, q0.as_ptr(), 1, 2, 0, &mut s),
            PT3_OK
        );
        // The same points given up front as queries of frame 2.
        let qb = [0.0f32, 489.6, 93.1, 2.0, 120.0, 100.0, 2.0, 300.5, 250.0];
        assert_eq!(
            pt3_tracker_new(model, w, h, qb.as_ptr(), 3, 2, 0, &mut batch),
            PT3_OK
        );
        pt3_model_free(model);
        assert_eq!(pt3_tracker_set_lookback(s, 1), PT3_OK);
        let added = [120.0f32, 100.0, 300.5, 250.0];
        let mut slots = [usize::MAX; 2];
        for (t, (rgb, _, _)) in frames.iter().enumerate() {
            for tr in [s, batch] {
                assert_eq!(
                    pt3_tracker_push_frame(tr, rgb.as_ptr(), w, h, w as usize * 3, null_mut()),
                    PT3_OK,
                    "{}",
                    last()
                );
            }
            if t == 2 {
                assert_eq!(
                    pt3_tracker_add_queries(s, added.as_ptr(), 2, slots.as_mut_ptr()),
                    PT3_OK,
                    "{}",
                    last()
                );
                assert_eq!(slots, [1, 2]);
                let mut q = [0.0f32; 3];
                assert_eq!(pt3_tracker_query(s, 2, q.as_mut_ptr()), PT3_OK);
                assert_eq!(q, [2.0, 300.5, 250.0]);
            }
        }
        // Frames 1.. (the lookback) as the batch tracker's; frame 0 NaN.
        let (mut a, mut b) = ([NAN_POINT; 3], [NAN_POINT; 3]);
        for t in 0..4 {
            assert_eq!(
                pt3_tracker_points(s, t, a.as_mut_ptr(), 3),
                PT3_OK,
                "{}",
                last()
            );
            assert_eq!(pt3_tracker_points(batch, t, b.as_mut_ptr(), 3), PT3_OK);
            for (i, (p, r)) in a.iter().zip(&b).enumerate() {
                if i > 0 && t == 0 {
                    assert!(p.x.is_nan() && p.visible == 0, "slot {i} frame 0: {p:?}");
                } else {
                    assert_eq!(
                        (p.x, p.y, p.visible, p.score),
                        (r.x, r.y, r.visible, r.score)
                    );
                }
            }
        }
        // Removal frees the slot for the next query; bad calls change nothing.
        let gone = [0usize];
        assert_eq!(pt3_tracker_remove_queries(s, gone.as_ptr(), 1), PT3_OK);
        assert_eq!(
            pt3_tracker_remove_queries(s, gone.as_ptr(), 1),
            PT3_ERR_INVALID
        );
        assert!(last().contains("slot 0 holds no live query"), "{}", last());
        let mut q = [0.0f32; 3];
        assert_eq!(pt3_tracker_query(s, 0, q.as_mut_ptr()), PT3_ERR_INVALID);
        let twice = [1usize, 1];
        assert_eq!(
            pt3_tracker_remove_queries(s, twice.as_ptr(), 2),
            PT3_ERR_INVALID
        );
        assert!(last().contains("twice"), "{}", last());
        let bad = [f32::NAN, 1.0];
        let mut one = [usize::MAX];
        assert_eq!(
            pt3_tracker_add_queries(s, bad.as_ptr(), 1, one.as_mut_ptr()),
            PT3_ERR_INVALID
        );
        assert!(last().contains("not finite"), "{}", last());
        assert_eq!(
            pt3_tracker_add_queries(s, null(), 1, one.as_mut_ptr()),
            PT3_ERR_NULL
        );
        assert_eq!(
            pt3_tracker_add_queries(s, added.as_ptr(), 1, null_mut()),
            PT3_ERR_NULL
        );
        assert_eq!(
            pt3_tracker_add_queries(s, added.as_ptr(), 1, one.as_mut_ptr()),
            PT3_OK
        );
        assert_eq!((one[0], pt3_tracker_num_queries(s)), (0, 3));
        pt3_tracker_free(s);
        pt3_tracker_free(batch);
    }
}
