//! `track`'s files: queries in (a CSV of `t,x,y`, or a grid) and tracks out (CSV, JSON or
//! NPZ, chosen by the extension).
//!
//! Coordinates are raster-convention pixels of the original frames: (0, 0) is the top-left
//! corner of the top-left pixel, the first pixel's centre is (0.5, 0.5).
//!
//! Outputs, for `n` queries and `T` frames:
//! * `.csv`: a header then one row per query and frame:
//!   `query,t,x,y,visible,score` (plus `X,Y,Z` with 3D), `visible` 0/1.
//! * `.json`: `{"width", "height", "frames", "queries": [[t, x, y], ...], "tracks": [[[x, y],
//!   ...] per frame] per query, "visible": [[bool]], "scores": [[f32]]}` (plus `"xyz"`).
//! * `.npz`: `queries` f32 `[n, 3]` (t, x, y), `tracks` f32 `[n, T, 2]`, `visible` bool
//!   `[n, T]`, `scores` f32 `[n, T]` (plus `xyz` f32 `[n, T, 3]`).

use std::path::Path;

use serde::Serialize;

use super::atomic::write_atomic;
use super::npz::NpzWriter;
use crate::error::{Error, Result};

/// A point to track: frame index `t` and (x, y) in raster pixels of that frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Query {
    pub t: usize,
    pub x: f32,
    pub y: f32,
}

/// One query in one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackPoint {
    /// Position, raster pixels of the original frame.
    pub x: f32,
    pub y: f32,
    /// The visibility head's call (sigmoid(logit) > 0.5).
    pub visible: bool,
    /// Cosine similarity of the match (1 in the query frame).
    pub score: f32,
    /// 3D position in the query frame's camera (NaN unless 3D is on).
    pub xyz: [f32; 3],
}

impl TrackPoint {
    /// Not computed yet (the query's frame has not arrived).
    pub const PENDING: TrackPoint = TrackPoint {
        x: f32::NAN,
        y: f32::NAN,
        visible: false,
        score: f32::NAN,
        xyz: [f32::NAN; 3],
    };

    /// Whether this point has not been computed (yet).
    pub fn is_pending(&self) -> bool {
        self.x.is_nan()
    }
}

/// Finished tracks: `[frames, queries]` points.
#[derive(Clone, Debug)]
pub struct Tracks {
    n: usize,
    frames: usize,
    points: Vec<TrackPoint>,
}

impl Tracks {
    /// `points` holds `[frames, n]` points, frame-major.
    pub(crate) fn from_points(n: usize, frames: usize, points: Vec<TrackPoint>) -> Self {
        debug_assert_eq!(points.len(), n * frames);
        Tracks { n, frames, points }
    }
    pub fn num_queries(&self) -> usize {
        self.n
    }
    pub fn num_frames(&self) -> usize {
        self.frames
    }
    /// Query `i` in frame `t`.
    pub fn get(&self, i: usize, t: usize) -> TrackPoint {
        self.points[t * self.n + i]
    }
}

/// Reads queries from a CSV of `t,x,y` rows (a header row is allowed; `#` starts a comment).
/// Every query is checked against the frame size (0 <= x <= width, 0 <= y <= height).
pub fn read_queries(path: &Path, size: (u32, u32)) -> Result<Vec<Query>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    parse_queries(&text, size)
        .map_err(|(line, msg)| Error::format(path, format!("line {line}: {msg}")))
}

/// [`read_queries`] on text; errors carry the 1-based line number.
pub fn parse_queries(
    text: &str,
    (w, h): (u32, u32),
) -> std::result::Result<Vec<Query>, (usize, String)> {
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if out.is_empty() && fields.iter().any(|f| f.parse::<f64>().is_err()) && fields.len() == 3 {
            let lower: Vec<String> = fields.iter().map(|f| f.to_ascii_lowercase()).collect();
            if lower == ["t", "x", "y"] {
                continue; // header
            }
        }
        if fields.len() != 3 {
            return Err((
                i + 1,
                format!("expected `t,x,y`, got {} fields in {raw:?}", fields.len()),
            ));
        }
        let t: usize = fields[0].parse().map_err(|_| {
            (
                i + 1,
                format!("t = {:?} is not a frame index (0, 1, ...)", fields[0]),
            )
        })?;
        let num = |k: usize, name: &str| -> std::result::Result<f32, (usize, String)> {
            let v: f32 = fields[k]
                .parse()
                .map_err(|_| (i + 1, format!("{name} = {:?} is not a number", fields[k])))?;
            if !v.is_finite() {
                return Err((i + 1, format!("{name} = {v} is not finite")));
            }
            Ok(v)
        };
        let (x, y) = (num(1, "x")?, num(2, "y")?);
        if x < 0.0 || x > w as f32 || y < 0.0 || y > h as f32 {
            return Err((
                i + 1,
                format!("point ({x}, {y}) is outside the {w}x{h} frames"),
            ));
        }
        out.push(Query { t, x, y });
    }
    if out.is_empty() {
        return Err((0, "no queries".into()));
    }
    Ok(out)
}

/// An `n` x `n` grid of queries in frame `t`, at the centres of an even partition of the frame.
pub fn grid_queries(n: usize, t: usize, (w, h): (u32, u32)) -> Vec<Query> {
    let mut out = Vec::with_capacity(n * n);
    for r in 0..n {
        for c in 0..n {
            out.push(Query {
                t,
                x: (c as f32 + 0.5) * w as f32 / n as f32,
                y: (r as f32 + 0.5) * h as f32 / n as f32,
            });
        }
    }
    out
}

#[derive(Serialize)]
struct JsonTracks<'a> {
    width: u32,
    height: u32,
    frames: usize,
    queries: Vec<[f32; 3]>,
    tracks: Vec<Vec<[f32; 2]>>,
    visible: Vec<Vec<bool>>,
    scores: Vec<Vec<f32>>,
    #[serde(skip_serializing_if = "Option::is_none")]
    xyz: Option<Vec<Vec<[f32; 3]>>>,
    #[serde(skip)]
    _p: std::marker::PhantomData<&'a ()>,
}

/// Writes tracks to `path` in the format its extension names (`.csv`, `.json`, `.npz`).
/// The file is written next to its final name and renamed into place when complete.
pub fn write_tracks(
    path: &Path,
    tracks: &Tracks,
    queries: &[Query],
    size: (u32, u32),
    with_3d: bool,
) -> Result<()> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    let (n, t_len) = (tracks.num_queries(), tracks.num_frames());
    match ext.as_str() {
        "npz" => {
            let mut w = NpzWriter::create(path)?;
            let q: Vec<f32> = queries
                .iter()
                .flat_map(|q| [q.t as f32, q.x, q.y])
                .collect();
            w.add("queries", &[n, 3], &q)?;
            let mut xy = Vec::with_capacity(n * t_len * 2);
            let mut vis = Vec::with_capacity(n * t_len);
            let mut score = Vec::with_capacity(n * t_len);
            let mut xyz = Vec::with_capacity(if with_3d { n * t_len * 3 } else { 0 });
            for i in 0..n {
                for t in 0..t_len {
                    let p = tracks.get(i, t);
                    xy.extend([p.x, p.y]);
                    vis.push(p.visible);
                    score.push(p.score);
                    if with_3d {
                        xyz.extend(p.xyz);
                    }
                }
            }
            w.add("tracks", &[n, t_len, 2], &xy)?;
            w.add("visible", &[n, t_len], &vis)?;
            w.add("scores", &[n, t_len], &score)?;
            if with_3d {
                w.add("xyz", &[n, t_len, 3], &xyz)?;
            }
            w.finish()
        }
        "csv" => {
            let mut s = String::from(if with_3d {
                "query,t,x,y,visible,score,X,Y,Z\n"
            } else {
                "query,t,x,y,visible,score\n"
            });
            for i in 0..n {
                for t in 0..t_len {
                    let p = tracks.get(i, t);
                    s.push_str(&format!(
                        "{i},{t},{},{},{},{}",
                        p.x,
                        p.y,
                        u8::from(p.visible),
                        p.score
                    ));
                    if with_3d {
                        s.push_str(&format!(",{},{},{}", p.xyz[0], p.xyz[1], p.xyz[2]));
                    }
                    s.push('\n');
                }
            }
            write_atomic(path, s.as_bytes())
        }
        "json" => {
            let rows = |f: &dyn Fn(usize, usize) -> f32| -> Vec<Vec<f32>> {
                (0..n)
                    .map(|i| (0..t_len).map(|t| f(i, t)).collect())
                    .collect()
            };
            let j = JsonTracks {
                width: size.0,
                height: size.1,
                frames: t_len,
                queries: queries.iter().map(|q| [q.t as f32, q.x, q.y]).collect(),
                tracks: (0..n)
                    .map(|i| {
                        (0..t_len)
                            .map(|t| {
                                let p = tracks.get(i, t);
                                [p.x, p.y]
                            })
                            .collect()
                    })
                    .collect(),
                visible: (0..n)
                    .map(|i| (0..t_len).map(|t| tracks.get(i, t).visible).collect())
                    .collect(),
                scores: rows(&|i, t| tracks.get(i, t).score),
                xyz: with_3d.then(|| {
                    (0..n)
                        .map(|i| (0..t_len).map(|t| tracks.get(i, t).xyz).collect())
                        .collect()
                }),
                _p: std::marker::PhantomData,
            };
            let text = serde_json::to_string(&j)
                .map_err(|e| Error::format(path, format!("cannot encode JSON: {e}")))?;
            write_atomic(path, text.as_bytes())
        }
        _ => Err(Error::format(
            path,
            "unknown output format: the file name must end in .csv, .json or .npz",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_queries_with_header_and_comments() {
        let q = parse_queries(
            "t,x,y\n# a comment\n0, 10.5, 20\n\n3,0,48 # edge\n",
            (64, 48),
        )
        .unwrap();
        assert_eq!(
            q,
            vec![
                Query {
                    t: 0,
                    x: 10.5,
                    y: 20.0
                },
                Query {
                    t: 3,
                    x: 0.0,
                    y: 48.0
                }
            ]
        );
    }

    #[test]
    fn rejects_bad_queries_with_the_line() {
        let size = (64, 48);
        for (text, line, what) in [
            ("0,1\n", 1, "3 fields"),
            ("0,1,2\n-1,2,3\n", 2, "frame index"),
            ("0,1,2\n0,abc,3\n", 2, "not a number"),
            ("0,nan,3\n", 1, "not finite"),
            ("0,65,3\n", 1, "outside"),
            ("0,6,-0.5\n", 1, "outside"),
            ("# nothing\n", 0, "no queries"),
        ] {
            let (l, msg) = parse_queries(text, size).unwrap_err();
            assert_eq!(l, line, "{text:?}: {msg}");
            assert!(
                msg.contains(what.split(' ').next_back().unwrap()),
                "{text:?}: {msg}"
            );
        }
    }

    #[test]
    fn grid_is_centred() {
        let g = grid_queries(2, 1, (100, 50));
        let xy: Vec<(f32, f32)> = g.iter().map(|q| (q.x, q.y)).collect();
        assert_eq!(
            xy,
            vec![(25.0, 12.5), (75.0, 12.5), (25.0, 37.5), (75.0, 37.5)]
        );
        assert!(g.iter().all(|q| q.t == 1));
    }
}
