//! Track sampling on visible surfaces and the exact occlusion test.

use super::math::V3;
use super::render::{cast, normal_cam, ray_dir, FrameState};
use super::rng::Rng;
use super::scene::Scene;
use super::{OCCLUSION_ABSOLUTE, OCCLUSION_RELATIVE};

/// Where a world point is seen in one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Seen {
    /// Projection (pixels, raster convention), clamped to a finite range (see docs/formats.md).
    pub x: f64,
    pub y: f64,
    /// Camera-space depth.
    pub z: f64,
    pub out_of_frame: bool,
    /// Out of frame, or hidden by a nearer surface.
    pub occluded: bool,
}

/// Projects world point `p` in frame `fs` and runs the exact occlusion test: visible iff it
/// projects inside the frame, z > 0, and the nearest surface along the ray through its exact
/// projection has depth >= z (1 - relative) - absolute.
pub fn observe(scene: &Scene, fs: &FrameState, p: V3) -> Seen {
    let k = &scene.k;
    let (w, h) = (scene.width as f64, scene.height as f64);
    let q = fs.w2c.apply(p);
    let z = q.z;
    let zc = z.max(1e-3);
    let x = (k[0] * q.x / zc + k[2]).clamp(-10.0 * w, 11.0 * w);
    let y = (k[1] * q.y / zc + k[3]).clamp(-10.0 * h, 11.0 * h);
    let out = !(z > 0.0 && (0.0..w).contains(&x) && (0.0..h).contains(&y));
    let occluded = out
        || match cast(scene, fs, x, y) {
            Some(hit) => hit.tau < z * (1.0 - OCCLUSION_RELATIVE) - OCCLUSION_ABSOLUTE,
            None => false,
        };
    Seen {
        x,
        y,
        z,
        out_of_frame: out,
        occluded,
    }
}

/// Sampled tracks of one video (row-major arrays as in annotations.npz).
#[derive(Clone, Debug, Default)]
pub struct TrackSet {
    pub n: usize,
    /// [N, T, 2]
    pub tracks_2d: Vec<f32>,
    /// [N, T, 3]
    pub tracks_3d: Vec<f32>,
    /// [N, T]
    pub occluded: Vec<bool>,
    /// [N, T]
    pub out_of_frame: Vec<bool>,
    /// [N]
    pub track_object: Vec<i32>,
    /// The frame each track was sampled at (visible there).
    pub query_frame: Vec<usize>,
}

/// Samples `n` tracks: each at a random frame, on a random visible surface point (a moving
/// object's with probability `dynamic_share` where one can be found), followed through all
/// frames by moving the point with its object.
pub fn sample(
    scene: &Scene,
    states: &[FrameState],
    n: usize,
    dynamic_share: f64,
    seed: u64,
) -> TrackSet {
    let mut rng = Rng::derive(seed, &[0x7AC5]);
    let nt = states.len();
    let (w, h) = (scene.width as f64, scene.height as f64);
    let mut out = TrackSet {
        n,
        ..Default::default()
    };
    let has_objects = scene.num_objects() > 0;
    for _ in 0..n {
        let want_dynamic = has_objects && rng.chance(dynamic_share);
        let mut found = None;
        for attempt in 0..600 {
            // after many misses, give up on a moving object
            let dynamic = want_dynamic && attempt < 400;
            let t0 = rng.below(nt);
            let fs = &states[t0];
            let (x, y) = (rng.range(0.0, w), rng.range(0.0, h));
            let Some(hit) = cast(scene, fs, x, y) else {
                continue;
            };
            let prim = &scene.prims[hit.prim];
            if (prim.owner > 0) != dynamic {
                continue;
            }
            let d = ray_dir(&scene.k, x, y);
            let nrm = normal_cam(fs, &hit, d);
            if nrm.dot(d.normalized()).abs() < 0.1 {
                continue; // too grazing: ill-defined appearance
            }
            let p_obj = prim.local.apply(hit.c);
            let p_world = fs.poses[prim.owner].apply(p_obj);
            if observe(scene, fs, p_world).occluded {
                continue; // numerically on an edge
            }
            found = Some((t0, prim.owner, p_obj));
            break;
        }
        let (t0, owner, p_obj) = found.unwrap_or((0, 0, V3::default()));
        out.query_frame.push(t0);
        out.track_object.push(owner as i32);
        for fs in states {
            let p = fs.poses[owner].apply(p_obj);
            let s = observe(scene, fs, p);
            out.tracks_2d.extend([s.x as f32, s.y as f32]);
            out.tracks_3d.extend([p.x as f32, p.y as f32, p.z as f32]);
            out.occluded.push(s.occluded);
            out.out_of_frame.push(s.out_of_frame);
        }
    }
    out
}
