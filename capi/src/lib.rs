//! The C library of pointst3r: the streaming tracker behind opaque handles.
//!
//! Every function returns a [`Pt3Status`] (0 = [`PT3_OK`]) and never unwinds into C: a panic
//! is caught at the boundary and reported as [`PT3_ERR_PANIC`]. After a failed call,
//! [`pt3_last_error`] gives the library's message (naming the file and field where there is
//! one) as a C string, per thread. Null pointers, sizes that do not match and out-of-range
//! values are refused with [`PT3_ERR_INVALID`] or [`PT3_ERR_NULL`], never read.
//!
//! Handles: a [`Pt3Model`] (a loaded bundle, read-only, may be shared by trackers on several
//! threads) and a [`Pt3Tracker`] (one stream of frames and its queries; one thread at a time).
//! The header `capi/include/pointst3r.h` is generated from this file by cbindgen.

#![allow(clippy::missing_safety_doc)]

use std::cell::RefCell;
use std::ffi::{c_char, c_int, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;
use std::sync::Arc;

use pointst3r::runtime::{bundle, FrameView};
use pointst3r::Error;
use pointst3r::{
    Bundle, Decode, Network, PointTracker, Query, TrackPoint, TrackerOptions, Tracks, ViterbiParams,
};

/// A status code: 0 is success, anything else an error whose message [`pt3_last_error`] gives.
pub type Pt3Status = c_int;
/// Success.
pub const PT3_OK: Pt3Status = 0;
/// A required pointer argument was null.
pub const PT3_ERR_NULL: Pt3Status = 1;
/// An argument is out of range or inconsistent (sizes, queries, options).
pub const PT3_ERR_INVALID: Pt3Status = 2;
/// A file could not be read (missing bundle, unreadable image).
pub const PT3_ERR_IO: Pt3Status = 3;
/// A file is malformed (corrupt bundle, model.json field, image).
pub const PT3_ERR_FORMAT: Pt3Status = 4;
/// The caller's output buffer is too small (nothing was written).
pub const PT3_ERR_BUFFER: Pt3Status = 5;
/// The library panicked (a bug: please report the message).
pub const PT3_ERR_PANIC: Pt3Status = 6;

/// Pass as `frame` to [`pt3_tracker_points`] for the latest frame pushed.
pub const PT3_LATEST: usize = usize::MAX;

/// A loaded model bundle (opaque).
pub struct Pt3Model {
    net: Arc<Network>,
}

/// A tracker: queries followed through frames pushed one at a time (opaque); queries can be
/// added and removed between frames.
pub struct Pt3Tracker {
    tracker: PointTracker,
    size: (u32, u32),
    /// Frame buffer reused for pushes whose rows are padded (packed rows are read in place).
    scratch: Option<image::RgbImage>,
    /// The Viterbi path of every frame pushed so far ([`pt3_tracker_decode`]); cleared by the
    /// next push.
    decoded: Option<Tracks>,
}

/// Parameters of the Viterbi decoder (README "Decoding"); [`pt3_viterbi_defaults`] fills the
/// defaults of `pointst3r track --decode viterbi`.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct Pt3Viterbi {
    /// Candidates (local maxima of the cosine map) per query and frame, 1 to 64.
    pub k: u32,
    /// Motion scale, pixels at 256 wide.
    pub sigma: f32,
    /// Largest step between visible frames, pixels at 256 wide.
    pub cap: f32,
    /// Temperature of the match scores.
    pub temperature: f32,
    /// Streaming (fixed-lag smoothing): frame t's points are final once frame t + lag has been
    /// pushed, memory bounded by the lag (a history longer than it may be set); negative: the
    /// offline path, decoded by [`pt3_tracker_decode`] over the whole video.
    pub lag: i32,
    /// Share of the motion cost a step into or out of a frame the visibility head calls
    /// occluded pays, 0 to 1 (0: free; 1: the head's call plays no part in the path).
    pub occluded_motion: f32,
    /// 1: the query's own position is among every frame's candidates (`--viterbi-stay`, the
    /// default), so a point that does not move can stay put; 0: the map's peaks alone.
    pub stay: c_int,
}

/// One query in one frame.
#[repr(C)]
#[derive(Clone, Copy, Debug)]
pub struct Pt3Point {
    /// Position in raster pixels of the original frame ((0, 0) is the top-left corner of the
    /// top-left pixel); NaN while the query's frame has not arrived.
    pub x: f32,
    pub y: f32,
    /// 1 if the visibility head calls the point visible, else 0.
    pub visible: i32,
    /// Cosine similarity of the match (1 in the query frame; NaN while pending).
    pub score: f32,
    /// 3D position in the query frame's camera (NaN unless the tracker has 3D on).
    pub xyz: [f32; 3],
}

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_error(msg: &str) {
    let c = CString::new(msg.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

/// A failed call: its status and message.
struct Fail(Pt3Status, String);

impl From<Error> for Fail {
    fn from(e: Error) -> Self {
        let code = match &e {
            Error::Io { .. } => PT3_ERR_IO,
            Error::Field { .. } | Error::Format { .. } => PT3_ERR_FORMAT,
            _ => PT3_ERR_INVALID,
        };
        Fail(code, e.to_string())
    }
}

fn invalid(msg: impl Into<String>) -> Fail {
    Fail(PT3_ERR_INVALID, msg.into())
}

fn null(what: &str) -> Fail {
    Fail(PT3_ERR_NULL, format!("{what} is a null pointer"))
}

/// Runs `f`, turning errors and panics into a status and the thread's last error.
fn guard(f: impl FnOnce() -> Result<(), Fail>) -> Pt3Status {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(Ok(())) => PT3_OK,
        Ok(Err(Fail(code, msg))) => {
            set_error(&msg);
            code
        }
        Err(p) => {
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            set_error(&format!("pointst3r panicked: {msg}"));
            PT3_ERR_PANIC
        }
    }
}

unsafe fn opt_str<'a>(p: *const c_char, what: &str) -> Result<Option<&'a str>, Fail> {
    if p.is_null() {
        return Ok(None);
    }
    // SAFETY: the caller passes a NUL-terminated string (the header's contract).
    let s = unsafe { CStr::from_ptr(p) };
    s.to_str()
        .map(Some)
        .map_err(|_| invalid(format!("{what} is not UTF-8")))
}

/// The library's version, a static NUL-terminated string.
#[no_mangle]
pub extern "C" fn pt3_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// The message of the last failed call on this thread ("" if none). The pointer stays valid
/// until the next failing call on this thread.
#[no_mangle]
pub extern "C" fn pt3_last_error() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

/// Opens and loads a model bundle.
///
/// `path`: the bundle folder (holding model.json), or NULL for the committed default model
/// (`$POINTST3R_MODEL`, else models/pointst3r-small beside the executable, in its prefix's
/// share/pointst3r, in the current folder or in the source tree) at `precision`
/// ("fp32", "fp16", "int8"; NULL = fp32; ignored when `path` is given). `three_d` non-zero
/// also loads the pointmap graph (needed by trackers with 3D on). On success `*out` holds the
/// model; free it with [`pt3_model_free`].
#[no_mangle]
pub unsafe extern "C" fn pt3_model_open(
    path: *const c_char,
    precision: *const c_char,
    three_d: c_int,
    out: *mut *mut Pt3Model,
) -> Pt3Status {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        // SAFETY: `out` is non-null and points to a writable pointer (the header's contract).
        unsafe { *out = std::ptr::null_mut() };
        // SAFETY: NUL-terminated strings or null (the header's contract).
        let path = unsafe { opt_str(path, "path") }?;
        let precision = unsafe { opt_str(precision, "precision") }?;
        let dir = match path {
            Some(p) => PathBuf::from(p),
            None => bundle::default_dir_in(precision, &model_roots())?,
        };
        let b = Bundle::open(&dir)?;
        let opts = TrackerOptions {
            three_d: three_d != 0,
            ..TrackerOptions::default()
        };
        let net = Network::load_with(&b, opts.load_options())?;
        let model = Box::new(Pt3Model { net: Arc::new(net) });
        // SAFETY: checked non-null above.
        unsafe { *out = Box::into_raw(model) };
        Ok(())
    })
}

/// The network's input size (frames of any size are resized to it).
#[no_mangle]
pub unsafe extern "C" fn pt3_model_input_size(
    model: *const Pt3Model,
    width: *mut u32,
    height: *mut u32,
) -> Pt3Status {
    guard(|| {
        // SAFETY: a handle from pt3_model_open or null (the header's contract).
        let m = unsafe { model.as_ref() }.ok_or_else(|| null("model"))?;
        if width.is_null() || height.is_null() {
            return Err(null("width or height"));
        }
        let (w, h) = m.net.input_size();
        // SAFETY: both checked non-null.
        unsafe {
            *width = w;
            *height = h;
        }
        Ok(())
    })
}

/// Frees a model (NULL is ignored). Trackers made from it keep what they need and stay usable.
#[no_mangle]
pub unsafe extern "C" fn pt3_model_free(model: *mut Pt3Model) {
    if !model.is_null() {
        // SAFETY: a handle from pt3_model_open, freed once (the header's contract).
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(model) })));
    }
}

/// Creates a tracker for frames of `width` x `height` pixels.
///
/// `queries`: `n_queries` rows of 3 floats (t, x, y): the frame index the query starts in and
/// the point in raster pixels of that frame (0 <= x <= width, 0 <= y <= height); `n_queries`
/// may be 0 (`queries` then NULL) for a stream whose queries come later
/// ([`pt3_tracker_add_queries`]). `threads`:
/// pairs decoded at once (0 = the number of cores). `three_d` non-zero fills each point's xyz
/// (the model must have been opened with 3D). On success `*out` holds the tracker; free it
/// with [`pt3_tracker_free`].
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_new(
    model: *const Pt3Model,
    width: u32,
    height: u32,
    queries: *const f32,
    n_queries: usize,
    threads: u32,
    three_d: c_int,
    out: *mut *mut Pt3Tracker,
) -> Pt3Status {
    // SAFETY: the caller's pointers, passed on under the same contract.
    unsafe {
        tracker_new(
            model,
            (width, height),
            queries,
            n_queries,
            threads,
            three_d,
            Decode::Argmax,
            None,
            out,
        )
    }
}

/// [`pt3_tracker_new`] with a decoder.
#[allow(clippy::too_many_arguments)]
unsafe fn tracker_new(
    model: *const Pt3Model,
    (width, height): (u32, u32),
    queries: *const f32,
    n_queries: usize,
    threads: u32,
    three_d: c_int,
    decode: Decode,
    lag: Option<usize>,
    out: *mut *mut Pt3Tracker,
) -> Pt3Status {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        // SAFETY: checked non-null; a writable pointer (the header's contract).
        unsafe { *out = std::ptr::null_mut() };
        // SAFETY: a handle from pt3_model_open or null.
        let m = unsafe { model.as_ref() }.ok_or_else(|| null("model"))?;
        if n_queries > 0 && queries.is_null() {
            return Err(null("queries"));
        }
        let len = n_queries
            .checked_mul(3)
            .filter(|&l| l <= isize::MAX as usize / 4)
            .ok_or_else(|| invalid(format!("n_queries {n_queries} is too large")))?;
        let rows = if n_queries == 0 {
            &[][..]
        } else {
            // SAFETY: non-null, `n_queries * 3` floats (the header's contract); length checked.
            unsafe { std::slice::from_raw_parts(queries, len) }
        };
        let mut q = Vec::with_capacity(n_queries);
        for (i, r) in rows.chunks_exact(3).enumerate() {
            let t = r[0];
            if !(t.is_finite() && t >= 0.0 && t.fract() == 0.0 && t < 1e9) {
                return Err(invalid(format!(
                    "query {i}: frame index {t} is not a whole number >= 0"
                )));
            }
            q.push(Query {
                t: t as usize,
                x: r[1],
                y: r[2],
            });
        }
        let mut opts = TrackerOptions {
            three_d: three_d != 0,
            decode,
            lag,
            ..TrackerOptions::default()
        };
        if threads > 0 {
            opts.threads = threads as usize;
        }
        let tracker = PointTracker::new(m.net.clone(), (width, height), &q, opts)?;
        let t = Box::new(Pt3Tracker {
            tracker,
            size: (width, height),
            scratch: None,
            decoded: None,
        });
        // SAFETY: checked non-null above.
        unsafe { *out = Box::into_raw(t) };
        Ok(())
    })
}

/// Fills `out` with the Viterbi decoder's defaults (those of `pointst3r track --decode
/// viterbi`).
#[no_mangle]
pub unsafe extern "C" fn pt3_viterbi_defaults(out: *mut Pt3Viterbi) -> Pt3Status {
    guard(|| {
        if out.is_null() {
            return Err(null("out"));
        }
        let d = ViterbiParams::default();
        // SAFETY: checked non-null; a writable Pt3Viterbi (the header's contract).
        unsafe {
            *out = Pt3Viterbi {
                k: d.k as u32,
                sigma: d.sigma,
                cap: d.cap,
                temperature: d.temperature,
                lag: -1,
                occluded_motion: d.occluded_motion,
                stay: c_int::from(d.stay),
            }
        };
        Ok(())
    })
}

/// As [`pt3_tracker_new`], with the Viterbi decoder (`viterbi`: its parameters, from
/// [`pt3_viterbi_defaults`] or your own): [`pt3_tracker_points`] gives each frame's provisional
/// (argmax) points while frames arrive, and after [`pt3_tracker_decode`] the path's. Keeps
/// every frame (no history).
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn pt3_tracker_new_viterbi(
    model: *const Pt3Model,
    width: u32,
    height: u32,
    queries: *const f32,
    n_queries: usize,
    threads: u32,
    three_d: c_int,
    viterbi: *const Pt3Viterbi,
    out: *mut *mut Pt3Tracker,
) -> Pt3Status {
    // SAFETY: a readable Pt3Viterbi or null (the header's contract).
    let Some(v) = (unsafe { viterbi.as_ref() }).copied() else {
        return guard(|| Err(null("viterbi")));
    };
    let p = ViterbiParams {
        k: v.k as usize,
        sigma: v.sigma,
        cap: v.cap,
        temperature: v.temperature,
        occluded_motion: v.occluded_motion,
        stay: v.stay != 0,
    };
    if let Err(e) = p.validate() {
        return guard(|| Err(invalid(e)));
    }
    // SAFETY: the caller's pointers, passed on under the same contract.
    unsafe {
        tracker_new(
            model,
            (width, height),
            queries,
            n_queries,
            threads,
            three_d,
            Decode::Viterbi(p),
            usize::try_from(v.lag).ok(),
            out,
        )
    }
}

/// Decodes every frame pushed so far along the Viterbi path (a tracker from
/// [`pt3_tracker_new_viterbi`], every query's frame arrived): [`pt3_tracker_points`] then
/// reads the path's points until the next push. With a lag, the frames already final keep
/// their points and the last `lag` frames are decoded as the stream's end allows. The network
/// does not run again.
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_decode(tracker: *mut Pt3Tracker) -> Pt3Status {
    guard(|| {
        // SAFETY: a handle from pt3_tracker_new or null.
        let t = unsafe { tracker.as_mut() }.ok_or_else(|| null("tracker"))?;
        let decode = t.tracker.options().decode;
        if !matches!(decode, Decode::Viterbi(_)) {
            return Err(invalid(
                "this tracker decodes each frame on its own (argmax): make it with \
                 pt3_tracker_new_viterbi to decode a path",
            ));
        }
        t.decoded = Some(t.tracker.tracks()?);
        Ok(())
    })
}

/// Pushes the next frame: `rgb` holds `height` rows of `width` RGB8 pixels, row `y` starting
/// at `rgb + y * stride` (stride >= 3 * width bytes). Tracks every query whose frame has
/// arrived into it (and, when this is some queries' frame, those back through the earlier
/// frames). `frame_index` (may be NULL) receives the new frame's index.
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_push_frame(
    tracker: *mut Pt3Tracker,
    rgb: *const u8,
    width: u32,
    height: u32,
    stride: usize,
    frame_index: *mut usize,
) -> Pt3Status {
    guard(|| {
        // SAFETY: a handle from pt3_tracker_new or null, used by one thread at a time.
        let t = unsafe { tracker.as_mut() }.ok_or_else(|| null("tracker"))?;
        if rgb.is_null() {
            return Err(null("rgb"));
        }
        if (width, height) != t.size {
            return Err(invalid(format!(
                "the frame is {width}x{height}, the tracker was created for {}x{} frames",
                t.size.0, t.size.1
            )));
        }
        let row = width as usize * 3;
        if stride < row {
            return Err(invalid(format!(
                "stride {stride} is less than 3 * width = {row} bytes"
            )));
        }
        let total = stride
            .checked_mul(height as usize - 1)
            .and_then(|s| s.checked_add(row))
            .filter(|&l| l <= isize::MAX as usize)
            .ok_or_else(|| invalid("stride * height overflows"))?;
        // SAFETY: non-null; the caller provides `(height - 1) * stride + 3 * width` readable
        // bytes (the header's contract); the length is checked for overflow above.
        let src = unsafe { std::slice::from_raw_parts(rgb, total) };
        // A path decoded earlier does not cover the new frame.
        t.decoded = None;
        let idx = if stride == row {
            // Packed rows: tracked in place, no copy.
            let view = FrameView::from_raw(width, height, src)
                .ok_or_else(|| invalid("the frame buffer is smaller than width * height * 3"))?;
            t.tracker.push_frame(&view)?
        } else {
            let img = t
                .scratch
                .get_or_insert_with(|| image::RgbImage::new(width, height));
            for (y, dst) in img.chunks_exact_mut(row).enumerate() {
                dst.copy_from_slice(&src[y * stride..y * stride + row]);
            }
            t.tracker.push_frame(&*img)?
        };
        if !frame_index.is_null() {
            // SAFETY: checked non-null; a writable size_t (the header's contract).
            unsafe { *frame_index = idx };
        }
        Ok(())
    })
}

/// Copies frame `frame`'s points (one per query, in query order) into `out`, which has room
/// for `capacity` points. `frame` is an index below [`pt3_tracker_num_frames`] or
/// [`PT3_LATEST`]. Points of a frame before a later query frame are filled in when that query
/// frame arrives; a query whose frame has not arrived reads as NaN. With `capacity` below the
/// number of queries nothing is copied and [`PT3_ERR_BUFFER`] is returned.
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_points(
    tracker: *const Pt3Tracker,
    frame: usize,
    out: *mut Pt3Point,
    capacity: usize,
) -> Pt3Status {
    guard(|| {
        // SAFETY: a handle from pt3_tracker_new or null.
        let t = unsafe { tracker.as_ref() }.ok_or_else(|| null("tracker"))?;
        let frames = t.tracker.num_frames();
        let f = if frame == PT3_LATEST {
            frames
                .checked_sub(1)
                .ok_or_else(|| invalid("no frame has been pushed yet"))?
        } else {
            frame
        };
        if f >= frames {
            return Err(invalid(format!(
                "frame {f} has not been pushed ({frames} frames so far)"
            )));
        }
        let path: Vec<TrackPoint>;
        let points: &[TrackPoint] = match &t.decoded {
            Some(d) => {
                path = (0..d.num_queries()).map(|i| d.get(i, f)).collect();
                &path
            }
            None => t.tracker.frame(f).ok_or_else(|| {
                invalid(format!(
                    "frame {f}'s points were dropped (history); frames {}.. are kept",
                    t.tracker.first_kept_frame()
                ))
            })?,
        };
        let n = t.tracker.num_queries();
        if capacity < n {
            return Err(Fail(
                PT3_ERR_BUFFER,
                format!("the buffer holds {capacity} points, the tracker has {n} queries"),
            ));
        }
        if out.is_null() {
            return Err(null("out"));
        }
        // SAFETY: non-null with room for `capacity >= n` points (the header's contract).
        let dst = unsafe { std::slice::from_raw_parts_mut(out, n) };
        for (d, p) in dst.iter_mut().zip(points) {
            *d = Pt3Point {
                x: p.x,
                y: p.y,
                visible: i32::from(p.visible),
                score: p.score,
                xyz: p.xyz,
            };
        }
        Ok(())
    })
}

/// Keeps the points of only the last `frames` to `2 * frames` frames once every query frame
/// has arrived, so that memory stays flat on an endless stream; older frames then read as
/// [`PT3_ERR_INVALID`] in [`pt3_tracker_points`]. `frames == 0` keeps every frame (the
/// default). Takes effect from the next pushed frame.
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_set_history(
    tracker: *mut Pt3Tracker,
    frames: usize,
) -> Pt3Status {
    guard(|| {
        // SAFETY: a handle from pt3_tracker_new or null.
        let t = unsafe { tracker.as_mut() }.ok_or_else(|| null("tracker"))?;
        t.tracker
            .set_history(if frames == 0 { None } else { Some(frames) });
        Ok(())
    })
}

/// Lets [`pt3_tracker_add_queries`] start points while streaming: `frames >= 0` keeps the
/// encoder tokens of the newest frame and the `frames` before it (about 196 KB a frame for the
/// small model), so an added query is tracked back through up to `frames` earlier frames;
/// `frames < 0` (the default) keeps only what the tracker's queries need. Takes effect from
/// now on (tokens already dropped stay dropped): call it before pushing frames.
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_set_lookback(
    tracker: *mut Pt3Tracker,
    frames: i32,
) -> Pt3Status {
    guard(|| {
        // SAFETY: a handle from pt3_tracker_new or null.
        let t = unsafe { tracker.as_mut() }.ok_or_else(|| null("tracker"))?;
        t.tracker.set_lookback(usize::try_from(frames).ok());
        Ok(())
    })
}

/// Adds `n_points` queries at the points `xy` (`2 * n_points` floats: x, y in raster pixels of
/// the original frame) of the newest frame pushed (of frame 0 before any), tracked back
/// through the lookback ([`pt3_tracker_set_lookback`]) at once and forward from the next
/// frame. Writes each one's slot (its index in [`pt3_tracker_points`]'s output; removed
/// queries' slots are reused first) to `slots`, which has room for `n_points`. Nothing changes
/// on an error (a point not finite or outside the frame; no lookback once the newest frame's
/// tokens are gone).
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_add_queries(
    tracker: *mut Pt3Tracker,
    xy: *const f32,
    n_points: usize,
    slots: *mut usize,
) -> Pt3Status {
    guard(|| {
        // SAFETY: a handle from pt3_tracker_new or null.
        let t = unsafe { tracker.as_mut() }.ok_or_else(|| null("tracker"))?;
        if n_points == 0 {
            return Ok(());
        }
        if xy.is_null() {
            return Err(null("xy"));
        }
        if slots.is_null() {
            return Err(null("slots"));
        }
        let len = n_points
            .checked_mul(2)
            .filter(|&l| l <= isize::MAX as usize / 4)
            .ok_or_else(|| invalid(format!("n_points {n_points} is too large")))?;
        // SAFETY: non-null, `2 * n_points` floats (the header's contract); length checked.
        let xy = unsafe { std::slice::from_raw_parts(xy, len) };
        let points: Vec<(f32, f32)> = xy.chunks_exact(2).map(|p| (p[0], p[1])).collect();
        let got = t.tracker.add_queries(&points)?;
        t.decoded = None;
        // SAFETY: non-null with room for `n_points` slots (the header's contract).
        unsafe { std::slice::from_raw_parts_mut(slots, n_points) }.copy_from_slice(&got);
        Ok(())
    })
}

/// Stops tracking the queries in the `n_slots` slots `slots`: from the next frame their points
/// read as NaN until the slot is reused by [`pt3_tracker_add_queries`] (with the Viterbi
/// decoder their points so far are decoded now). Nothing changes on an error (a slot holding
/// no live query, or given twice).
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_remove_queries(
    tracker: *mut Pt3Tracker,
    slots: *const usize,
    n_slots: usize,
) -> Pt3Status {
    guard(|| {
        // SAFETY: a handle from pt3_tracker_new or null.
        let t = unsafe { tracker.as_mut() }.ok_or_else(|| null("tracker"))?;
        if n_slots == 0 {
            return Ok(());
        }
        if slots.is_null() {
            return Err(null("slots"));
        }
        if n_slots > isize::MAX as usize / 8 {
            return Err(invalid(format!("n_slots {n_slots} is too large")));
        }
        // SAFETY: non-null, `n_slots` values (the header's contract); length checked.
        let s = unsafe { std::slice::from_raw_parts(slots, n_slots) };
        t.tracker.remove_queries(s)?;
        t.decoded = None;
        Ok(())
    })
}

/// Writes the query in `slot` as (t, x, y) to `out` (3 floats); [`PT3_ERR_INVALID`] when the
/// slot holds no live query (removed, or past [`pt3_tracker_num_queries`]).
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_query(
    tracker: *const Pt3Tracker,
    slot: usize,
    out: *mut f32,
) -> Pt3Status {
    guard(|| {
        // SAFETY: a handle from pt3_tracker_new or null.
        let t = unsafe { tracker.as_ref() }.ok_or_else(|| null("tracker"))?;
        let q = t
            .tracker
            .query(slot)
            .ok_or_else(|| invalid(format!("slot {slot} holds no live query")))?;
        if out.is_null() {
            return Err(null("out"));
        }
        // SAFETY: non-null with room for 3 floats (the header's contract).
        unsafe { std::slice::from_raw_parts_mut(out, 3) }.copy_from_slice(&[q.t as f32, q.x, q.y]);
        Ok(())
    })
}

/// Frames pushed so far (0 for a null tracker).
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_num_frames(tracker: *const Pt3Tracker) -> usize {
    // SAFETY: a handle from pt3_tracker_new or null.
    unsafe { tracker.as_ref() }.map_or(0, |t| t.tracker.num_frames())
}

/// Number of query slots: the queries given to [`pt3_tracker_new`] and those added, a removed
/// query's slot counting until it is reused (0 for a null tracker).
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_num_queries(tracker: *const Pt3Tracker) -> usize {
    // SAFETY: a handle from pt3_tracker_new or null.
    unsafe { tracker.as_ref() }.map_or(0, |t| t.tracker.num_queries())
}

/// Frees a tracker (NULL is ignored).
#[no_mangle]
pub unsafe extern "C" fn pt3_tracker_free(tracker: *mut Pt3Tracker) {
    if !tracker.is_null() {
        // SAFETY: a handle from pt3_tracker_new, freed once (the header's contract).
        let _ = catch_unwind(AssertUnwindSafe(|| drop(unsafe { Box::from_raw(tracker) })));
    }
}

/// Decodes a JPEG or PNG file the way the command-line tool does (JPEG byte-identical to
/// Pillow's decoder) into a new buffer of `*width * *height * 3` RGB8 bytes (stride
/// `3 * width`). Free the buffer with [`pt3_image_free`].
#[no_mangle]
pub unsafe extern "C" fn pt3_image_read(
    path: *const c_char,
    rgb: *mut *mut u8,
    width: *mut u32,
    height: *mut u32,
) -> Pt3Status {
    guard(|| {
        if rgb.is_null() || width.is_null() || height.is_null() {
            return Err(null("rgb, width or height"));
        }
        // SAFETY: checked non-null.
        unsafe { *rgb = std::ptr::null_mut() };
        // SAFETY: a NUL-terminated string or null.
        let p = unsafe { opt_str(path, "path") }?.ok_or_else(|| null("path"))?;
        let img = pointst3r::io::imageio::read_rgb(std::path::Path::new(p))?;
        let (w, h) = img.dimensions();
        let buf = img.into_raw().into_boxed_slice();
        // SAFETY: all three checked non-null; the buffer is freed by pt3_image_free with the
        // same length (recomputed from the dimensions).
        unsafe {
            *width = w;
            *height = h;
            *rgb = Box::into_raw(buf).cast();
        }
        Ok(())
    })
}

/// Frees a buffer from [`pt3_image_read`] (NULL is ignored); `width` and `height` are the
/// values it returned.
#[no_mangle]
pub unsafe extern "C" fn pt3_image_free(rgb: *mut u8, width: u32, height: u32) {
    if !rgb.is_null() {
        let len = width as usize * height as usize * 3;
        // SAFETY: a buffer of exactly `len` bytes from pt3_image_read (the header's contract).
        let _ = catch_unwind(AssertUnwindSafe(|| {
            drop(unsafe { Box::from_raw(std::ptr::slice_from_raw_parts_mut(rgb, len)) })
        }));
    }
}

/// The folders the default model is looked for in: beside this library when it is a shared
/// one (`<lib dir>/models`, `<lib dir>/../share/pointst3r/models`: the release archive's
/// `lib/` and `share/`), then the library's places ([`bundle::default_roots`]: beside the
/// executable, its prefix, `./models`, the source tree).
fn model_roots() -> Vec<PathBuf> {
    let mut roots = Vec::new();
    if let Some(dir) = library_dir() {
        roots.push(dir.join("models"));
        if let Some(prefix) = dir.parent() {
            roots.push(prefix.join("share/pointst3r/models"));
        }
    }
    for r in bundle::default_roots() {
        if !roots.contains(&r) {
            roots.push(r);
        }
    }
    roots
}

/// The folder of the shared object holding this code (`None` when it is linked statically
/// into the executable, whose folder [`bundle::default_roots`] already has, or unknown).
#[cfg(unix)]
fn library_dir() -> Option<PathBuf> {
    use std::ffi::CStr;
    use std::os::unix::ffi::OsStrExt;
    let mut info: libc::Dl_info = unsafe {
        // SAFETY: Dl_info is plain data (pointers and integers); all-zero is a valid value.
        std::mem::zeroed()
    };
    let addr = model_roots as *const libc::c_void;
    // SAFETY: dladdr only reads the address (a function of this object) and writes `info`.
    let found = unsafe { libc::dladdr(addr, &mut info) };
    if found == 0 || info.dli_fname.is_null() {
        return None;
    }
    // SAFETY: dladdr succeeded, so dli_fname is a NUL-terminated path owned by the loader.
    let name = unsafe { CStr::from_ptr(info.dli_fname) };
    let path = PathBuf::from(std::ffi::OsStr::from_bytes(name.to_bytes()));
    let exe = std::env::current_exe().ok();
    let real = std::fs::canonicalize(&path).ok()?;
    if exe.and_then(|e| std::fs::canonicalize(e).ok()).as_ref() == Some(&real) {
        return None;
    }
    real.parent().map(std::path::Path::to_path_buf)
}

#[cfg(not(unix))]
fn library_dir() -> Option<PathBuf> {
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn last() -> String {
        // SAFETY: pt3_last_error returns a valid NUL-terminated string.
        unsafe { CStr::from_ptr(pt3_last_error()) }
            .to_string_lossy()
            .into_owned()
    }

    #[test]
    fn null_pointers_and_bad_values_are_refused() {
        unsafe {
            assert_eq!(
                pt3_model_open(std::ptr::null(), std::ptr::null(), 0, std::ptr::null_mut()),
                PT3_ERR_NULL
            );
            assert!(last().contains("out"), "{}", last());
            let mut m: *mut Pt3Model = std::ptr::null_mut();
            let missing = CString::new("/nonexistent/bundle").unwrap();
            assert_eq!(
                pt3_model_open(missing.as_ptr(), std::ptr::null(), 0, &mut m),
                PT3_ERR_IO
            );
            assert!(m.is_null());
            assert!(last().contains("/nonexistent/bundle"), "{}", last());
            let bad = CString::new("fp64").unwrap();
            assert_eq!(
                pt3_model_open(std::ptr::null(), bad.as_ptr(), 0, &mut m),
                PT3_ERR_INVALID
            );
            assert!(last().contains("fp64"), "{}", last());
            let mut t: *mut Pt3Tracker = std::ptr::null_mut();
            let q = [0.0f32, 1.0, 1.0];
            assert_eq!(
                pt3_tracker_new(std::ptr::null(), 8, 8, q.as_ptr(), 1, 0, 0, &mut t),
                PT3_ERR_NULL
            );
            let mut idx = 0usize;
            let px = [0u8; 12];
            assert_eq!(
                pt3_tracker_push_frame(std::ptr::null_mut(), px.as_ptr(), 2, 2, 6, &mut idx),
                PT3_ERR_NULL
            );
            let mut pts = [Pt3Point {
                x: 0.0,
                y: 0.0,
                visible: 0,
                score: 0.0,
                xyz: [0.0; 3],
            }];
            assert_eq!(
                pt3_tracker_points(std::ptr::null(), 0, pts.as_mut_ptr(), 1),
                PT3_ERR_NULL
            );
            assert_eq!(pt3_tracker_num_frames(std::ptr::null()), 0);
            pt3_tracker_free(std::ptr::null_mut());
            pt3_model_free(std::ptr::null_mut());
            let (mut buf, mut w, mut h) = (std::ptr::null_mut(), 0u32, 0u32);
            let img = CString::new("/nonexistent.jpg").unwrap();
            assert_eq!(
                pt3_image_read(img.as_ptr(), &mut buf, &mut w, &mut h),
                PT3_ERR_IO
            );
            assert!(buf.is_null());
            assert_eq!(
                pt3_image_read(std::ptr::null(), &mut buf, &mut w, &mut h),
                PT3_ERR_NULL
            );
        }
    }

    #[test]
    fn panics_become_a_status() {
        let s = guard(|| panic!("boom"));
        assert_eq!(s, PT3_ERR_PANIC);
        assert!(last().contains("boom"));
        assert_eq!(guard(|| Ok(())), PT3_OK);
    }
}
