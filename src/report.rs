//! `pointst3r report`: bundles side by side on one dataset — size, memory, load time,
//! latency, accuracy and fidelity to the fp32 bundle — as markdown, JSON and an
//! accuracy-vs-latency SVG.
//!
//! Each bundle is measured in a child process (`pointst3r report-worker`) so its peak RSS is
//! its own; the parent then compares predictions and descriptors with the reference bundle.

use std::fmt::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::data::{self, Format};
use crate::error::{Error, Result};
use crate::eval::{self, PredictionWriter};
use crate::io::npz::NpzReader;
use crate::metrics::QueryMode;
use crate::runtime::{Bundle, Network};
use crate::tracker::{ModelTracker, PointTracker, Query, TrackerOptions};

/// Queries of the latency measurement (an 8 x 8 grid on the first frame).
pub const LATENCY_QUERIES: usize = 64;
/// Frames pushed in the latency measurement by default (the first is not timed).
pub const LATENCY_FRAMES: usize = 25;

/// What one worker measured for one bundle.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BundleRow {
    pub bundle: PathBuf,
    pub name: String,
    pub precision: String,
    /// Bytes of the bundle's files.
    pub bytes: u64,
    /// Peak resident memory of the worker process (`VmHWM`), loading, timing and evaluating.
    pub peak_rss_bytes: u64,
    /// Opening (checksums included) and loading the graphs, seconds.
    pub load_s: f64,
    /// Median ms per target frame, streaming (`PointTracker::push_frame`: encode, decode,
    /// match) with 64 queries on one thread.
    pub ms_per_frame: f64,
    /// Every timed frame, ms.
    pub frame_ms: Vec<f64>,
    /// Scores (fractions): keys `all`, `static`, `dynamic` -> AJ / delta_avg / OA.
    pub scores: std::collections::BTreeMap<String, [f64; 3]>,
    /// 3D scores (fractions; datasets with 3D ground truth, `eval --3d`): keys `all`,
    /// `static`, `dynamic` -> tapnet's 3D-AJ / APD and the paper's APD (0.1 - 1 m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scores_3d: Option<std::collections::BTreeMap<String, [f64; 3]>>,
    /// Predictions file the worker wrote.
    pub predictions: PathBuf,
    /// Fidelity to the reference bundle (filled by the parent).
    #[serde(default)]
    pub fidelity: Option<Fidelity>,
}

/// Agreement with the reference (fp32) bundle.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Fidelity {
    pub reference: String,
    /// Share of predicted track points within 1 and 2 pixels (stored frames) of the reference's.
    pub within_1px: f64,
    pub within_2px: f64,
    /// Share of occlusion flags equal to the reference's.
    pub occlusion_agreement: f64,
    /// Mean cosine between the two bundles' descriptors over every pixel of the sampled pairs.
    pub desc_cosine: f64,
}

fn peak_rss() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse::<u64>().ok())
        })
        .map_or(0, |kb| kb * 1024)
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    if s.is_empty() {
        return f64::NAN;
    }
    let m = s.len() / 2;
    if s.len() % 2 == 1 {
        s[m]
    } else {
        0.5 * (s[m - 1] + s[m])
    }
}

/// Whether `dataset`'s videos carry what `eval --3d` needs (checked on the first video).
pub fn has_3d_truth(dataset: &Path) -> Result<bool> {
    let ds = data::open(dataset, Format::Auto)?;
    if ds.is_empty() {
        return Ok(false);
    }
    Ok(eval::three_d::check_truth(&ds.video(0)?).is_ok())
}

/// The worker: measures `bundle` on `dataset` and returns its row (predictions written to
/// `predictions`, which must not exist). Latency: the first `latency_frames` frames of the
/// first video streamed (the first untimed), one thread. With `three_d`, the accuracy run
/// also scores the model's own 3D tracks (its pointmap graph loaded for it).
pub fn run_worker(
    dataset: &Path,
    bundle_dir: &Path,
    predictions: &Path,
    threads: usize,
    latency_frames: usize,
    three_d: bool,
    progress: &mut dyn FnMut(&str),
) -> Result<BundleRow> {
    if latency_frames < 2 {
        return Err(Error::Invalid(format!(
            "latency needs at least 2 frames (the first is not timed), got {latency_frames}"
        )));
    }
    let ds = data::open(dataset, Format::Auto)?;
    if ds.is_empty() {
        return Err(Error::format(dataset, "the dataset has no videos"));
    }
    let t0 = Instant::now();
    let bundle = Bundle::open(bundle_dir)?;
    let net = Arc::new(Network::load(&bundle)?);
    let load_s = t0.elapsed().as_secs_f64();
    let m = bundle.manifest();
    let bytes = m.files.values().map(|f| f.bytes).sum();

    // Latency: stream the first video's first frames with an 8 x 8 grid, one thread.
    let video = ds.video(0)?;
    let (fw, fh) = video.frames.size();
    let side = (LATENCY_QUERIES as f64).sqrt() as usize;
    let queries: Vec<Query> = (0..LATENCY_QUERIES)
        .map(|k| Query {
            t: 0,
            x: (k % side) as f32 * fw as f32 / side as f32 + 0.5 * fw as f32 / side as f32,
            y: (k / side) as f32 * fh as f32 / side as f32 + 0.5 * fh as f32 / side as f32,
        })
        .collect();
    let opts = TrackerOptions {
        threads: 1,
        ..TrackerOptions::default()
    };
    let mut tracker = PointTracker::new(net.clone(), (fw, fh), &queries, opts)?;
    let mut frame_ms = Vec::new();
    for t in 0..latency_frames.min(video.num_frames()) {
        let img = video.frames.get(t, ds.path())?;
        let s = Instant::now();
        tracker.push_frame(&img)?;
        if t > 0 {
            frame_ms.push(s.elapsed().as_secs_f64() * 1e3);
        }
    }
    drop(tracker);
    progress("latency measured");

    // Accuracy on the whole dataset.
    let net = Arc::try_unwrap(net).map_err(|_| Error::Invalid("network still shared".into()))?;
    let opts = TrackerOptions {
        threads: threads.max(1),
        three_d,
        ..TrackerOptions::default()
    };
    let mut tracker = if three_d {
        drop(net);
        ModelTracker::load(&bundle, opts)?
    } else {
        ModelTracker::with_options(net, opts)
    };
    let mut writer = PredictionWriter::create(predictions)?;
    let opts_3d = eval::three_d::Options3d::default();
    let report = eval::evaluate_with(
        ds.as_ref(),
        &mut tracker,
        QueryMode::First,
        eval::Shard::ALL,
        three_d.then_some(&opts_3d),
        Some(&mut writer),
        &mut |name| progress(name),
    )?;
    writer.finish()?;
    let mut scores = std::collections::BTreeMap::new();
    let triple = |m: &crate::metrics::Metrics| {
        [
            m.get("average_jaccard").unwrap_or(f64::NAN),
            m.get("average_pts_within_thresh").unwrap_or(f64::NAN),
            m.get("occlusion_accuracy").unwrap_or(f64::NAN),
        ]
    };
    scores.insert("all".to_string(), triple(&report.mean));
    if let Some(d) = &report.dynamic {
        scores.insert("dynamic".to_string(), triple(d));
    }
    if let Some(s) = &report.static_ {
        scores.insert("static".to_string(), triple(s));
    }
    let scores_3d = report.three_d.as_ref().map(|r| {
        let t = |m: &eval::three_d::Scores3d| {
            [
                m.tapnet.get("average_jaccard").unwrap_or(f64::NAN),
                m.tapnet
                    .get("average_pts_within_thresh")
                    .unwrap_or(f64::NAN),
                m.pointst3r
                    .get("average_pts_within_thresh")
                    .unwrap_or(f64::NAN),
            ]
        };
        let mut s = std::collections::BTreeMap::new();
        s.insert("all".to_string(), t(&r.mean));
        if let Some(d) = &r.dynamic {
            s.insert("dynamic".to_string(), t(d));
        }
        if let Some(st) = &r.static_ {
            s.insert("static".to_string(), t(st));
        }
        s
    });
    Ok(BundleRow {
        bundle: bundle_dir.to_path_buf(),
        name: m.name.clone(),
        precision: m.precision.clone(),
        bytes,
        peak_rss_bytes: peak_rss(),
        load_s,
        ms_per_frame: median(&frame_ms),
        frame_ms,
        scores,
        scores_3d,
        predictions: predictions.to_path_buf(),
        fidelity: None,
    })
}

/// Track agreement of two prediction files over every video of `dataset` in both.
pub fn track_agreement(dataset: &Path, a: &Path, b: &Path) -> Result<(f64, f64, f64)> {
    let ds = data::open(dataset, Format::Auto)?;
    let mut ra = NpzReader::open(a)?;
    let mut rb = NpzReader::open(b)?;
    let (mut n, mut w1, mut w2, mut occ_same) = (0usize, 0usize, 0usize, 0usize);
    for i in 0..ds.len() {
        let name = ds.name(i).to_string();
        let key = format!("{name}/tracks");
        if !ra.keys().contains(&key) || !rb.keys().contains(&key) {
            continue;
        }
        let (w, h) = ds.video(i)?.frames.size();
        let ta = ra.read_f32(&key, 3)?;
        let tb = rb.read_f32(&key, 3)?;
        if ta.shape() != tb.shape() {
            return Err(Error::field(
                b,
                &key,
                format!("shape {:?}, the reference has {:?}", tb.shape(), ta.shape()),
            ));
        }
        for (pa, pb) in ta
            .as_slice()
            .unwrap_or(&[])
            .chunks_exact(2)
            .zip(tb.as_slice().unwrap_or(&[]).chunks_exact(2))
        {
            let dx = f64::from(pa[0] - pb[0]) * f64::from(w);
            let dy = f64::from(pa[1] - pb[1]) * f64::from(h);
            let d = (dx * dx + dy * dy).sqrt();
            n += 1;
            w1 += usize::from(d <= 1.0);
            w2 += usize::from(d <= 2.0);
        }
        let oa = ra.read_bool(&format!("{name}/occluded"), 2)?;
        let ob = rb.read_bool(&format!("{name}/occluded"), 2)?;
        occ_same += oa.iter().zip(ob.iter()).filter(|(x, y)| x == y).count();
    }
    if n == 0 {
        return Err(Error::Invalid(format!(
            "{} and {} share no video of {}",
            a.display(),
            b.display(),
            dataset.display()
        )));
    }
    Ok((
        w1 as f64 / n as f64,
        w2 as f64 / n as f64,
        occ_same as f64 / n as f64,
    ))
}

/// Mean descriptor cosine between two bundles over every pixel of a few pairs of the first
/// video (query frame 0 against frames spread through the video).
pub fn descriptor_cosine(dataset: &Path, a: &Network, b: &Network) -> Result<f64> {
    let ds = data::open(dataset, Format::Auto)?;
    let video = ds.video(0)?;
    let t = video.num_frames();
    let targets: Vec<usize> = [t / 4, t / 2, 3 * t / 4, t - 1]
        .into_iter()
        .filter(|&k| k > 0)
        .collect();
    let (ta0, tb0) = {
        let img = video.frames.get(0, ds.path())?;
        (a.encode(&img)?, b.encode(&img)?)
    };
    let c = a.desc_dim();
    let (mut sum, mut n) = (0f64, 0usize);
    for k in targets {
        let img = video.frames.get(k, ds.path())?;
        let (oa, ob) = (
            a.decode(&ta0, &a.encode(&img)?)?,
            b.decode(&tb0, &b.encode(&img)?)?,
        );
        for (da, db) in [(oa.desc1(), ob.desc1()), (oa.desc2(), ob.desc2())] {
            let (s, k) = crate::calibrate::cosine_sum(da, db, c);
            sum += s;
            n += k;
        }
    }
    Ok(sum / n.max(1) as f64)
}

/// The markdown table of `rows`.
pub fn markdown(rows: &[BundleRow], dataset: &Path, cpu: &str) -> String {
    let mut s = format!(
        "Dataset `{}`, query mode `first`; latency: median ms per target frame over the first {} \
         target frames of the first video, streaming 64 queries on one thread (encode + decode + \
         match), {cpu}. Scores x100.\n\n",
        dataset.display(),
        rows.first().map_or(0, |r| r.frame_ms.len())
    );
    let with_3d = rows.iter().any(|r| r.scores_3d.is_some());
    s += "| bundle | precision | MB | peak RSS MB | load s | ms/frame | AJ | delta_avg | OA | AJ dyn | delta_avg dyn | OA dyn | AJ static | delta_avg static | OA static | within 1 px | within 2 px | desc cosine |";
    s += if with_3d {
        " 3D-AJ | APD 3D | APD 0.1-1 m | APD 3D dyn | APD 0.1-1 m dyn |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    } else {
        "\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    };
    for r in rows {
        let g = |k: &str, i: usize| {
            r.scores
                .get(k)
                .map_or("-".to_string(), |v| format!("{:.2}", v[i] * 100.0))
        };
        let (f1, f2, fc) = match &r.fidelity {
            Some(f) => (
                format!("{:.1} %", f.within_1px * 100.0),
                format!("{:.1} %", f.within_2px * 100.0),
                format!("{:.5}", f.desc_cosine),
            ),
            None => ("ref".into(), "ref".into(), "ref".into()),
        };
        let g3 = |k: &str, i: usize| {
            r.scores_3d
                .as_ref()
                .and_then(|m| m.get(k))
                .map_or("-".to_string(), |v| format!("{:.2}", v[i] * 100.0))
        };
        let cols_3d = if with_3d {
            format!(
                " {} | {} | {} | {} | {} |",
                g3("all", 0),
                g3("all", 1),
                g3("all", 2),
                g3("dynamic", 1),
                g3("dynamic", 2)
            )
        } else {
            String::new()
        };
        let _ = writeln!(
            s,
            "| {} | {} | {:.1} | {:.0} | {:.2} | {:.1} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {f1} | {f2} | {fc} |{cols_3d}",
            r.name,
            r.precision,
            r.bytes as f64 / 1e6,
            r.peak_rss_bytes as f64 / 1e6,
            r.load_s,
            r.ms_per_frame,
            g("all", 0),
            g("all", 1),
            g("all", 2),
            g("dynamic", 0),
            g("dynamic", 1),
            g("dynamic", 2),
            g("static", 0),
            g("static", 1),
            g("static", 2),
        );
    }
    s
}

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

/// An accuracy (delta_avg) against latency (ms per frame) scatter plot, one labelled point per
/// bundle, marker area proportional to the bundle's bytes.
pub fn svg_plot(rows: &[BundleRow], title: &str) -> String {
    let (w, h) = (720.0f64, 440.0f64);
    let (l, r, t, b) = (70.0, 30.0, 50.0, 60.0);
    let xs: Vec<f64> = rows.iter().map(|r| r.ms_per_frame).collect();
    let ys: Vec<f64> = rows
        .iter()
        .map(|r| r.scores.get("all").map_or(0.0, |v| v[1] * 100.0))
        .collect();
    let xmax = xs.iter().copied().fold(1.0, f64::max) * 1.15;
    let (ymin, ymax) = {
        let lo = ys.iter().copied().fold(f64::MAX, f64::min);
        let hi = ys.iter().copied().fold(f64::MIN, f64::max);
        let pad = ((hi - lo) * 0.25).max(1.0);
        ((lo - pad).max(0.0), (hi + pad).min(100.0))
    };
    let px = |x: f64| l + x / xmax * (w - l - r);
    let py = |y: f64| h - b - (y - ymin) / (ymax - ymin) * (h - t - b);
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" font-family=\"sans-serif\" font-size=\"13\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{}\" y=\"28\" text-anchor=\"middle\" font-size=\"16\">{}</text>\n",
        w / 2.0,
        xml_escape(title)
    );
    // Axes, ticks and grid.
    let _ = writeln!(
        s,
        "<line x1=\"{l}\" y1=\"{}\" x2=\"{}\" y2=\"{}\" stroke=\"black\"/>",
        h - b,
        w - r,
        h - b
    );
    let _ = writeln!(
        s,
        "<line x1=\"{l}\" y1=\"{t}\" x2=\"{l}\" y2=\"{}\" stroke=\"black\"/>",
        h - b
    );
    for k in 0..=5 {
        let xv = xmax * k as f64 / 5.0;
        let yv = ymin + (ymax - ymin) * k as f64 / 5.0;
        let _ = writeln!(s, "<line x1=\"{0}\" y1=\"{t}\" x2=\"{0}\" y2=\"{1}\" stroke=\"#ddd\"/><text x=\"{0}\" y=\"{2}\" text-anchor=\"middle\">{3:.0}</text>", px(xv), h - b, h - b + 18.0, xv);
        let _ = writeln!(s, "<line x1=\"{l}\" y1=\"{0}\" x2=\"{1}\" y2=\"{0}\" stroke=\"#ddd\"/><text x=\"{2}\" y=\"{3}\" text-anchor=\"end\">{4:.1}</text>", py(yv), w - r, l - 6.0, py(yv) + 4.0, yv);
    }
    let _ = writeln!(s, "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">median ms per target frame (64 queries, one thread) - lower is better</text>", (l + w - r) / 2.0, h - 18.0);
    let _ = writeln!(s, "<text x=\"18\" y=\"{}\" text-anchor=\"middle\" transform=\"rotate(-90 18 {})\">delta_avg x100 - higher is better</text>", (t + h - b) / 2.0, (t + h - b) / 2.0);
    let bmax = rows.iter().map(|r| r.bytes).max().unwrap_or(1) as f64;
    let colours = [
        "#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf",
    ];
    for (i, row) in rows.iter().enumerate() {
        let rad = 5.0 + 12.0 * (row.bytes as f64 / bmax).sqrt();
        let (cx, cy) = (px(xs[i]), py(ys[i]));
        let c = colours[i % colours.len()];
        let _ = writeln!(s, "<circle cx=\"{cx:.1}\" cy=\"{cy:.1}\" r=\"{rad:.1}\" fill=\"{c}\" fill-opacity=\"0.6\" stroke=\"{c}\"/>");
        let _ = writeln!(
            s,
            "<text x=\"{:.1}\" y=\"{:.1}\">{} ({:.1} MB, {:.1} ms, {:.2})</text>",
            cx + rad + 4.0,
            cy + 4.0 - 14.0 * (i % 2) as f64,
            xml_escape(&row.name),
            row.bytes as f64 / 1e6,
            row.ms_per_frame,
            ys[i]
        );
    }
    s += "</svg>\n";
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(name: &str, ms: f64, d: f64) -> BundleRow {
        let mut scores = std::collections::BTreeMap::new();
        scores.insert("all".to_string(), [0.1, d, 0.5]);
        BundleRow {
            bundle: name.into(),
            name: name.into(),
            precision: "fp32".into(),
            bytes: 1_000_000,
            peak_rss_bytes: 2_000_000,
            load_s: 0.5,
            ms_per_frame: ms,
            frame_ms: vec![ms],
            scores,
            scores_3d: None,
            predictions: "p.npz".into(),
            fidelity: None,
        }
    }

    #[test]
    fn median_of_odd_and_even() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn table_and_plot_carry_every_bundle() {
        let rows = vec![row("a<fp32>", 80.0, 0.117), row("b", 50.0, 0.1166)];
        let md = markdown(&rows, Path::new("data/val"), "test CPU");
        assert_eq!(
            md.lines()
                .filter(|l| l.starts_with("| a<fp32> |") || l.starts_with("| b |"))
                .count(),
            2
        );
        assert!(md.contains("| 11.70 |") && md.contains("| 80.0 |"), "{md}");
        let svg = svg_plot(&rows, "t");
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<circle").count(), 2);
        assert!(svg.contains("a&lt;fp32&gt;"), "names are escaped");
        assert!(!md.contains("APD"), "no 3D columns without 3D scores");
    }

    #[test]
    fn table_gains_3d_columns_when_a_row_has_them() {
        let mut a = row("a", 80.0, 0.117);
        let mut s3 = std::collections::BTreeMap::new();
        s3.insert("all".to_string(), [0.01, 0.02, 0.3]);
        s3.insert("dynamic".to_string(), [0.0, 0.04, 0.5]);
        a.scores_3d = Some(s3);
        let md = markdown(&[a, row("b", 50.0, 0.1)], Path::new("data/val"), "test CPU");
        let header = md.lines().find(|l| l.starts_with("| bundle")).unwrap();
        let sep = md.lines().find(|l| l.starts_with("|---")).unwrap();
        let cols = |l: &str| l.matches('|').count();
        assert!(header.contains("APD 0.1-1 m dyn"), "{md}");
        for l in md
            .lines()
            .filter(|l| l.starts_with("| a |") || l.starts_with("| b |"))
        {
            assert_eq!(cols(l), cols(header), "{l}");
        }
        assert_eq!(cols(sep), cols(header));
        assert!(
            md.contains("| 1.00 | 2.00 | 30.00 | 4.00 | 50.00 |"),
            "{md}"
        );
        assert!(md.contains("| - | - | - | - | - |"), "{md}");
    }
}
