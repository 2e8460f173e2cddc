//! The per-target-frame hot path (matching, bookkeeping, writing into the preallocated tracks)
//! makes no heap allocation after warm-up: proven with a counting global allocator. tract's
//! own allocations per decoder run are counted and printed (not asserted: they are tract's).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;
use std::sync::Arc;

use pointst3r::{Bundle, Decode, Network, PointTracker, Query, TrackerOptions, ViterbiParams};

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards every call to the system allocator unchanged; only bumps a thread-local
// counter (const-initialised, so touching it never allocates).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            COUNT.with(|c| c.set(c.get() + 1));
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            COUNT.with(|c| c.set(c.get() + 1));
        }
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Heap allocations `f` makes on this thread.
fn allocations<R>(f: impl FnOnce() -> R) -> (usize, R) {
    COUNT.with(|c| c.set(0));
    COUNTING.with(|c| c.set(true));
    let r = f();
    COUNTING.with(|c| c.set(false));
    (COUNT.with(Cell::get), r)
}

#[test]
fn matching_a_target_frame_allocates_nothing() {
    matching_allocates_nothing(Decode::Argmax);
}

/// The Viterbi decoder's per-frame part (whole cosine maps, peak search, candidates) too.
#[test]
fn viterbi_candidates_allocate_nothing() {
    matching_allocates_nothing(Decode::Viterbi(ViterbiParams::default()));
}

fn matching_allocates_nothing(decode: Decode) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/golden/tiny");
    let bundle = Bundle::open(&dir).unwrap();
    let net = Arc::new(Network::load(&bundle).unwrap());
    let (w, h) = (64u32, 48u32);
    let frames: Vec<image::RgbImage> = (0..4u8)
        .map(|t| {
            image::RgbImage::from_fn(w, h, |x, y| {
                image::Rgb([
                    (x * 4) as u8 ^ t,
                    (y * 5) as u8,
                    ((x + y) as u8).wrapping_mul(t),
                ])
            })
        })
        .collect();
    // Several queries in frame 0 and one in frame 2 (tracked back to frames 0 and 1).
    let mut queries: Vec<Query> = (0..20)
        .map(|i| Query {
            t: 0,
            x: (i * 3) as f32 + 0.25,
            y: (i * 2) as f32 + 1.0,
        })
        .collect();
    queries.push(Query {
        t: 2,
        x: 10.0,
        y: 10.0,
    });
    let opts = TrackerOptions {
        threads: 1,
        frames_hint: frames.len(),
        decode,
        ..TrackerOptions::default()
    };
    let mut tracker = PointTracker::new(net.clone(), (w, h), &queries, opts).unwrap();
    tracker.push_frames(&frames).unwrap(); // warm-up
    let mut session = net.session().unwrap();
    // The tracker keeps only the query frames' tokens now that both have arrived.
    assert!(tracker.tokens(0).is_some() && tracker.tokens(2).is_some());
    assert!(tracker.tokens(1).is_none() && tracker.tokens(3).is_none());
    assert_eq!(tracker.kept_tokens(), 2);
    let tokens: Vec<_> = frames
        .iter()
        .map(|f| net.encode_in(&mut session, f).unwrap())
        .collect();
    for (q, t) in [(0, 3), (0, 1), (2, 0), (2, 3)] {
        let out = net.decode_in(&mut session, &tokens[q], &tokens[t]).unwrap();
        let (n, r) = allocations(|| tracker.match_pair(q, t, &out, None));
        r.unwrap();
        assert_eq!(n, 0, "pair ({q}, {t}): matching made {n} heap allocations");
    }
    // The same points as the tracker's own run.
    let again = tracker.frame(3).unwrap()[0];
    assert!(!again.is_pending());

    // tract's share, for the record.
    let (dec, _) = allocations(|| net.decode_in(&mut session, &tokens[0], &tokens[1]).unwrap());
    let (enc, _) = allocations(|| net.encode_in(&mut session, &frames[0]).unwrap());
    eprintln!("tract allocations per run: decoder {dec}, encoder (with preprocessing) {enc}");
}

/// The streaming Viterbi decoder's per-frame step (fixed-lag smoothing): one recurrence step
/// and the backtrack that finalises the frame `lag` behind allocate nothing.
#[test]
fn fixed_lag_step_allocates_nothing() {
    use pointst3r::tracker::decode::{Candidate, LagChains};
    let p = ViterbiParams::default();
    let (n, lag) = (5usize, 8usize);
    let cands: Vec<Vec<Candidate>> = (0..40)
        .map(|f| {
            (0..p.k)
                .map(|j| Candidate {
                    x: (f * 3 + j * 7) as f32 % 97.0,
                    y: (f * 5 + j * 11) as f32 % 89.0,
                    score: 1.0 - j as f32 * 0.01,
                    xyz: [f32::NAN; 3],
                })
                .collect()
        })
        .collect();
    let mut chains = LagChains::new(n, p.k, lag);
    for f in 0..cands.len() {
        let (count, picks) = allocations(|| {
            let mut s = 0;
            for i in 0..n {
                let prev = (f > 0).then(|| (cands[f - 1].as_slice(), f % 7 != 1));
                let c = chains.push(i, (10.0, 10.0), prev, &cands[f], f % 7 != 0, &p, 1.0);
                if c >= lag {
                    s += chains.oldest_pick(i, lag + 1);
                }
            }
            s
        });
        assert_eq!(count, 0, "frame {f}: {count} heap allocations");
        assert!(picks < n * p.k);
    }
    assert_eq!(chains.len(0), cands.len());
}
