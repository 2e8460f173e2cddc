//! The model's tracker as an [`eval::Tracker`](super::Tracker), and its tracks as the
//! evaluation's [`Prediction`].

use ndarray::{Array2, Array3};

use super::{Prediction, Tracker};
use crate::data::Video;
use crate::error::{Error, Result};
use crate::metrics::QuerySet;
use crate::tracker::{ModelTracker, Query, Tracks};

impl Tracks {
    /// As the evaluation's prediction (tracks `[n, T, 2]`, occluded `[n, T]`).
    pub fn to_prediction(&self) -> Prediction {
        let mut tracks = Array3::<f32>::zeros((self.num_queries(), self.num_frames(), 2));
        let mut occluded = Array2::from_elem((self.num_queries(), self.num_frames()), false);
        let mut xyz = Array3::<f32>::zeros((self.num_queries(), self.num_frames(), 3));
        let mut any_3d = false;
        for t in 0..self.num_frames() {
            for i in 0..self.num_queries() {
                let p = self.get(i, t);
                tracks[[i, t, 0]] = p.x;
                tracks[[i, t, 1]] = p.y;
                occluded[[i, t]] = !p.visible;
                any_3d |= p.xyz.iter().all(|v| v.is_finite());
                for c in 0..3 {
                    xyz[[i, t, c]] = p.xyz[c];
                }
            }
        }
        Prediction {
            tracks,
            occluded,
            xyz: any_3d.then_some(xyz),
        }
    }
}

impl Tracker for ModelTracker {
    fn name(&self) -> String {
        format!("model {}", self.network().bundle().manifest().name)
    }

    fn predict(&mut self, video: &Video, queries: &QuerySet) -> Result<Prediction> {
        let source = std::path::Path::new(&video.name);
        let frames = (0..video.num_frames())
            .map(|t| video.frames.get(t, source))
            .collect::<Result<Vec<_>>>()?;
        let mut q = Vec::with_capacity(queries.len());
        for (i, r) in queries.query_points.outer_iter().enumerate() {
            let t = r[0];
            if !(t.is_finite() && t >= 0.0) {
                return Err(Error::Invalid(format!("query {i} has frame index {t}")));
            }
            q.push(Query {
                t: t.round_ties_even() as usize,
                x: r[2],
                y: r[1],
            });
        }
        Ok(self.track(&frames, &q)?.to_prediction())
    }
}
