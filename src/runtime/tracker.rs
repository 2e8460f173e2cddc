//! The PointSt3R tracker on the Rust runtime: the paper's procedure, as the reference tracker
//! (`models/pointst3r_net/tracker.py`) runs it.
//!
//! Every frame is encoded once. For each query frame q and every other frame t, the decoder
//! runs on (q, t) with q as view 1; each query's descriptor is bilinearly sampled from view 1's
//! map at the query point, matched by cosine against every pixel of view 2's map (argmax), and
//! the query is visible in t when view 1's visibility logit at the query pixel is positive
//! (sigmoid > 0.5). In the query frame itself a track is the query point, visible.
//!
//! Coordinates: queries and tracks are raster-convention pixels of the original frames; the
//! network works in its input size with pixel centres at integers, so a point maps to the
//! network as `x * W_in / W - 0.5` and an argmax pixel `j` maps back to `(j + 0.5) * W / W_in`.

use ndarray::{Array2, Array3};

use super::net::{Network, Tokens};
use crate::data::Video;
use crate::error::{Error, Result};
use crate::eval::{Prediction, Tracker};
use crate::matcher::{DescMap, Matcher};
use crate::metrics::QuerySet;

/// Tracks queries with a [`Network`].
pub struct ModelTracker {
    net: Network,
    /// Planar copies of the two descriptor maps when the graph gives `[H, W, C]`.
    planar1: Vec<f32>,
    planar2: Vec<f32>,
    on_pair: Option<Box<dyn FnMut() + Send>>,
}

fn to_planar(hwc: &[f32], c: usize, out: &mut [f32]) {
    let hw = hwc.len() / c;
    for (p, px) in hwc.chunks_exact(c).enumerate() {
        for (ch, v) in px.iter().enumerate() {
            out[ch * hw + p] = *v;
        }
    }
}

impl ModelTracker {
    /// A tracker on `net`.
    pub fn new(net: Network) -> Self {
        let (w, h) = net.input_size();
        let n = w as usize * h as usize * net.desc_dim();
        ModelTracker {
            net,
            planar1: vec![0.0; n],
            planar2: vec![0.0; n],
            on_pair: None,
        }
    }

    /// Calls `f` after every decoded pair (progress bars).
    pub fn on_pair(&mut self, f: impl FnMut() + Send + 'static) {
        self.on_pair = Some(Box::new(f));
    }

    /// The network.
    pub fn network(&self) -> &Network {
        &self.net
    }

    /// Number of decoder runs tracking `queries` on a `frames`-frame video takes.
    pub fn pairs_needed(queries: &QuerySet, frames: usize) -> usize {
        let mut qf: Vec<usize> = queries
            .query_points
            .column(0)
            .iter()
            .map(|t| t.round_ties_even() as usize)
            .collect();
        qf.sort_unstable();
        qf.dedup();
        qf.len() * frames.saturating_sub(1)
    }

    /// Tracks queries given as (t, x, y) raster pixels of `frames`-sized frames, with the frames'
    /// tokens already computed. Returns tracks `[n, T, 2]`, occluded `[n, T]`.
    pub fn track(
        &mut self,
        tokens: &[Tokens],
        frame_size: (u32, u32),
        queries_txy: &[[f32; 3]],
    ) -> Result<Prediction> {
        let t_len = tokens.len();
        let n = queries_txy.len();
        let (fw, fh) = (f64::from(frame_size.0), f64::from(frame_size.1));
        let (w, h) = self.net.input_size();
        let (wi, hi) = (w as usize, h as usize);
        let (sx, sy) = (f64::from(w) / fw, f64::from(h) / fh);
        let c = self.net.desc_dim();
        let mut tracks = Array3::<f32>::zeros((n, t_len, 2));
        let mut occluded = Array2::from_elem((n, t_len), false);
        let mut groups: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
        for (i, q) in queries_txy.iter().enumerate() {
            if !q.iter().all(|v| v.is_finite()) {
                return Err(Error::Invalid(format!(
                    "query {i} ({}, {}, {}) is not finite",
                    q[0], q[1], q[2]
                )));
            }
            let t = q[0].round_ties_even();
            if t < 0.0 || t as usize >= t_len {
                return Err(Error::Invalid(format!(
                    "query {i} is at frame {}, the video has {t_len}",
                    q[0]
                )));
            }
            groups.entry(t as usize).or_default().push(i);
        }
        let max_group = groups.values().map(Vec::len).max().unwrap_or(0);
        let mut matcher = Matcher::new(max_group, c, 1)?;
        for (&qt, rows) in &groups {
            // The query point in network coordinates (pixel centres at integers).
            let net_xy: Vec<(f32, f32)> = rows
                .iter()
                .map(|&i| {
                    let q = queries_txy[i];
                    (
                        (f64::from(q[1]) * sx - 0.5) as f32,
                        (f64::from(q[2]) * sy - 0.5) as f32,
                    )
                })
                .collect();
            for &i in rows {
                tracks[[i, qt, 0]] = queries_txy[i][1];
                tracks[[i, qt, 1]] = queries_txy[i][2];
            }
            for t in (0..t_len).filter(|&t| t != qt) {
                let out = self.net.decode(&tokens[qt], &tokens[t])?;
                let (d1, d2): (&[f32], &[f32]) = if self.net.planar() {
                    (out.desc1(), out.desc2())
                } else {
                    to_planar(out.desc1(), c, &mut self.planar1);
                    to_planar(out.desc2(), c, &mut self.planar2);
                    (&self.planar1, &self.planar2)
                };
                let map1 = DescMap::new(d1, c, hi, wi)?;
                let map2 = DescMap::new(d2, c, hi, wi)?;
                for (k, &(x, y)) in net_xy.iter().enumerate() {
                    map1.sample(x, y, matcher.query_mut(k))?;
                }
                let best = matcher.top_k(&map2, rows.len())?;
                let vis = out.vis1();
                for (k, &i) in rows.iter().enumerate() {
                    let (jx, jy) = best[k].xy(wi);
                    tracks[[i, t, 0]] = ((jx as f64 + 0.5) / sx) as f32;
                    tracks[[i, t, 1]] = ((jy as f64 + 0.5) / sy) as f32;
                    if let Some(v) = vis {
                        let (x, y) = net_xy[k];
                        let px = x.clamp(0.0, (wi - 1) as f32).floor() as usize;
                        let py = y.clamp(0.0, (hi - 1) as f32).floor() as usize;
                        let logit = v[py * wi + px];
                        occluded[[i, t]] = logit <= 0.0 || logit.is_nan();
                    }
                }
                if let Some(f) = self.on_pair.as_mut() {
                    f();
                }
            }
        }
        Ok(Prediction { tracks, occluded })
    }

    /// Encodes every frame of `video` once.
    pub fn encode_video(&self, video: &Video, source: &std::path::Path) -> Result<Vec<Tokens>> {
        (0..video.num_frames())
            .map(|t| self.net.encode(&video.frames.get(t, source)?))
            .collect()
    }
}

impl Tracker for ModelTracker {
    fn name(&self) -> String {
        format!("model {}", self.net.bundle().manifest().name)
    }

    fn predict(&mut self, video: &Video, queries: &QuerySet) -> Result<Prediction> {
        let tokens = self.encode_video(video, std::path::Path::new(&video.name))?;
        let q: Vec<[f32; 3]> = queries
            .query_points
            .outer_iter()
            .map(|r| [r[0], r[2], r[1]])
            .collect();
        self.track(&tokens, video.frames.size(), &q)
    }
}
