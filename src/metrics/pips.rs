//! PIPs++ / PointOdyssey metrics (aharley/pips2 `test_on_pod.py`) and the EgoPoints variants
//! (AhmadDarKhalil/EgoPoints `egopoints_eval_*.py`).
//!
//! Distances are Euclidean, in float32, between (x, y) points **already scaled to 256x256**
//! (pips2 divides by `(W / 256, H / 256)`; the caller does that, see [`super::scale_to_eval`]).
//! Unlike TAP-Vid, the mask is the annotation's *validity*: an occluded but valid point counts.
//!
//! * `d_{1,2,4,8,16}`: over frames t >= 1, the fraction of valid points with distance `< d`
//!   (strict); `d_avg` their mean (pips2's `d_avg`, EgoPoints' `delta_avg`).
//! * `d_star_{8,16,24}`, `d_star_avg`: the same with EgoPoints' thresholds {8, 16, 24}
//!   (`delta*_avg`).
//! * `survival_16`: with `ok_t = 1 - [dist_t > 16] * valid_t`, the mean over every track *and
//!   frame* (t = 0 included) of the running product `prod_{s <= t} ok_s`: the area under the
//!   survival curve, as pips2's `torch.mean(torch.cumprod(...))`.
//! * `median_traj_error` (MTE, pips2's `median_l2`): per track, the median distance over its
//!   valid frames (all frames, t = 0 included; numpy's median, the middle pair averaged in
//!   float32), then the mean over tracks. A track with no valid frame has a NaN median, which
//!   makes the mean NaN, as in pips2.
//!
//! Deviations from the reference, all below its own float32 noise: values are fractions, not
//! x100; pips2 divides by `1e-6 + count` (a relative 1e-6 / count less) where we divide by the
//! count, which makes a set with no valid point NaN instead of 0; sums are exact counts.

use ndarray::{ArrayView2, ArrayView3};

use super::{check2, check3, numpy_mean, Metrics};
use crate::error::Result;

/// pips2's `d_avg` thresholds (pixels at 256x256).
pub const PIPS_THRESHOLDS: [u32; 5] = [1, 2, 4, 8, 16];

/// EgoPoints' `delta*_avg` thresholds (pixels at 256x256).
pub const EGOPOINTS_STAR_THRESHOLDS: [u32; 3] = [8, 16, 24];

/// pips2's survival threshold (pixels at 256x256).
pub const SURVIVAL_THRESHOLD: f32 = 16.0;

/// The PIPs++ / PointOdyssey metrics of one video (see the [module docs](self)).
///
/// `gt_tracks`, `pred_tracks`: `[N, T, 2]` (x, y) at 256x256; `valid`: `[N, T]` annotation
/// validity. Keys: `d_1`, `d_2`, `d_4`, `d_8`, `d_16`, `d_avg`, `d_star_8`, `d_star_16`,
/// `d_star_24`, `d_star_avg`, `survival_16`, `median_traj_error` (the last in pixels at 256x256,
/// the others fractions).
pub fn pips_metrics(
    gt_tracks: ArrayView3<f32>,
    pred_tracks: ArrayView3<f32>,
    valid: ArrayView2<bool>,
) -> Result<Metrics> {
    const WHAT: &str = "pips_metrics";
    let (n, num_frames) = valid.dim();
    check3(WHAT, "gt_tracks", &gt_tracks, n, num_frames, 2)?;
    check3(WHAT, "pred_tracks", &pred_tracks, n, num_frames, 2)?;

    let dist = |i: usize, t: usize| -> f32 {
        let dx = pred_tracks[[i, t, 0]] - gt_tracks[[i, t, 0]];
        let dy = pred_tracks[[i, t, 1]] - gt_tracks[[i, t, 1]];
        (dx * dx + dy * dy).sqrt()
    };

    let mut m = Metrics::default();
    let fraction_within = |thr: f32| -> f64 {
        let mut hits = 0u64;
        let mut count = 0u64;
        for i in 0..n {
            for t in 1..num_frames {
                if valid[[i, t]] {
                    count += 1;
                    hits += u64::from(dist(i, t) < thr);
                }
            }
        }
        hits as f64 / count as f64
    };
    let plain: Vec<f64> = PIPS_THRESHOLDS
        .iter()
        .map(|&d| fraction_within(d as f32))
        .collect();
    for (d, v) in PIPS_THRESHOLDS.iter().zip(&plain) {
        m.insert(format!("d_{d}"), *v);
    }
    m.insert("d_avg", numpy_mean(&plain));
    let star: Vec<f64> = EGOPOINTS_STAR_THRESHOLDS
        .iter()
        .map(|&d| fraction_within(d as f32))
        .collect();
    for (d, v) in EGOPOINTS_STAR_THRESHOLDS.iter().zip(&star) {
        m.insert(format!("d_star_{d}"), *v);
    }
    m.insert("d_star_avg", numpy_mean(&star));

    // Survival: the running product of "not yet lost" per track, averaged over (n, t).
    let mut alive_sum = 0u64;
    for i in 0..n {
        let mut alive = true;
        for t in 0..num_frames {
            if valid[[i, t]] && dist(i, t) > SURVIVAL_THRESHOLD {
                alive = false;
            }
            alive_sum += u64::from(alive);
        }
    }
    m.insert("survival_16", alive_sum as f64 / (n * num_frames) as f64);

    // Median trajectory error.
    let mut medians = Vec::with_capacity(n);
    let mut d = Vec::with_capacity(num_frames);
    for i in 0..n {
        d.clear();
        d.extend(
            (0..num_frames)
                .filter(|&t| valid[[i, t]])
                .map(|t| dist(i, t)),
        );
        medians.push(f64::from(median_f32(&mut d)));
    }
    m.insert("median_traj_error", numpy_mean(&medians));
    Ok(m)
}

/// numpy's median of float32 values (the middle pair averaged in float32); NaN if empty or if
/// any value is NaN.
fn median_f32(v: &mut [f32]) -> f32 {
    if v.is_empty() || v.iter().any(|x| x.is_nan()) {
        return f32::NAN;
    }
    v.sort_by(f32::total_cmp);
    let h = v.len() / 2;
    if v.len() % 2 == 1 {
        v[h]
    } else {
        (v[h - 1] + v[h]) / 2.0
    }
}

/// EgoPoints' visibility accuracy over every frame (t = 0 included), masked by `vis_valid`:
/// keys `vis_acc` (all valid entries), `vis_acc_pos` (valid entries visible in the ground
/// truth), `vis_acc_neg` (valid entries not visible). Each is NaN when its mask is empty.
pub fn visibility_accuracy(
    gt_visible: ArrayView2<bool>,
    pred_visible: ArrayView2<bool>,
    vis_valid: ArrayView2<bool>,
) -> Result<Metrics> {
    const WHAT: &str = "visibility_accuracy";
    let (n, num_frames) = gt_visible.dim();
    check2(WHAT, "pred_visible", &pred_visible, n, num_frames)?;
    check2(WHAT, "vis_valid", &vis_valid, n, num_frames)?;
    let mut c = [[0u64; 2]; 2]; // [gt visible][correct]
    for ((&g, &p), &v) in gt_visible.iter().zip(&pred_visible).zip(&vis_valid) {
        if v {
            c[usize::from(g)][usize::from(g == p)] += 1;
        }
    }
    let acc = |right: u64, total: u64| right as f64 / total as f64;
    let mut m = Metrics::default();
    m.insert(
        "vis_acc",
        acc(c[0][1] + c[1][1], c[0][0] + c[0][1] + c[1][0] + c[1][1]),
    );
    m.insert("vis_acc_pos", acc(c[1][1], c[1][0] + c[1][1]));
    m.insert("vis_acc_neg", acc(c[0][1], c[0][0] + c[0][1]));
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{array, Array3};

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    #[test]
    fn pips_hand_computed() {
        // Ground truth at the origin; the prediction's distance along x per frame:
        // track 0: 0, 0.5, 3, 20 (all valid); track 1: 0, 30 (invalid), 17, 1.
        let gt = Array3::<f32>::zeros((2, 4, 2));
        let mut pred = gt.clone();
        for (t, d) in [0.0, 0.5, 3.0, 20.0].iter().enumerate() {
            pred[[0, t, 0]] = *d;
        }
        for (t, d) in [0.0, 30.0, 17.0, 1.0].iter().enumerate() {
            pred[[1, t, 0]] = *d;
        }
        let valid = array![[true, true, true, true], [true, false, true, true]];
        let m = pips_metrics(gt.view(), pred.view(), valid.view()).unwrap();
        // Frames t >= 1 with valid: 0.5, 3, 20, 17, 1 (five).
        // < 1: {0.5}; < 2: {0.5, 1}; < 4: {0.5, 3, 1}; < 8 and < 16: same three.
        let d = [1.0, 2.0, 3.0, 3.0, 3.0].map(|c| c / 5.0);
        for (k, thr) in PIPS_THRESHOLDS.iter().enumerate() {
            assert!(close(m.get(&format!("d_{thr}")).unwrap(), d[k]));
        }
        assert!(close(m.get("d_avg").unwrap(), 12.0 / 25.0));
        // d*: < 8: 3, < 16: 3, < 24: 5 (of five).
        assert!(close(m.get("d_star_24").unwrap(), 1.0));
        assert!(close(m.get("d_star_avg").unwrap(), (0.6 + 0.6 + 1.0) / 3.0));
        // Survival: track 0 alive at t0..t2, lost at t3 (20 > 16): 3 of 4. Track 1 alive at
        // t0 and t1 (30 but invalid), lost at t2 (17): 2 of 4. Mean over the 8 entries: 5/8.
        assert!(close(m.get("survival_16").unwrap(), 5.0 / 8.0));
        // MTE: track 0 median of {0, 0.5, 3, 20} = 1.75; track 1 of {0, 17, 1} = 1; mean 1.375.
        assert!(close(m.get("median_traj_error").unwrap(), 1.375));
        // A track with no valid frame: NaN median, NaN mean (pips2 / torch.mean).
        let none = array![[true, true, true, true], [false, false, false, false]];
        let m = pips_metrics(gt.view(), pred.view(), none.view()).unwrap();
        assert!(m.get("median_traj_error").unwrap().is_nan());
        // Mismatched shapes.
        assert!(pips_metrics(
            gt.view(),
            pred.slice(ndarray::s![.., ..3, ..]),
            valid.view()
        )
        .is_err());
    }

    #[test]
    fn visibility_accuracy_hand_computed() {
        let gt = array![[true, true, false, false]];
        let pred = array![[true, false, false, true]];
        let valid = array![[true, true, true, false]];
        let m = visibility_accuracy(gt.view(), pred.view(), valid.view()).unwrap();
        // Valid: t0 (vis, right), t1 (vis, wrong), t2 (occ, right).
        assert!(close(m.get("vis_acc").unwrap(), 2.0 / 3.0));
        assert!(close(m.get("vis_acc_pos").unwrap(), 0.5));
        assert!(close(m.get("vis_acc_neg").unwrap(), 1.0));
        assert!(visibility_accuracy(gt.view(), pred.t(), valid.view()).is_err());
    }
}
