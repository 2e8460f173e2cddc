//! TAP-Vid DAVIS, RGB-Stacking and RoboTAP pickles.
//!
//! DAVIS and RoboTAP are a dict `name -> record`, RGB-Stacking a list of records (named
//! `video_0`, `video_1`, ...). A record is a dict with `video` uint8 `[T, H, W, 3]`, `points`
//! float `[N, T, 2]` as (x, y) in [0, 1] and `occluded` bool `[N, T]`. As tapnet's readers do,
//! points are converted to pixels by multiplying by (W, H), which gives the raster convention.
//!
//! The pickle is memory-mapped and parsed once at open; frames stay ranges of the map.

use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3};

use super::{Dataset, Format, Frames, Video};
use crate::error::{Error, Result};
use crate::io::pickle::{self, NdArray, Value};

/// A dataset read from one TAP-Vid pickle (DAVIS / RGB-Stacking / RoboTAP).
pub struct TapvidPickle {
    path: PathBuf,
    videos: Vec<(String, Value)>,
}

/// Opens a DAVIS / RGB-Stacking / RoboTAP pickle.
pub fn open(path: &Path) -> Result<Box<dyn Dataset>> {
    let value = pickle::load(path)?;
    Ok(Box::new(from_value(path, value)?))
}

/// Builds the dataset from an already unpickled value.
pub fn from_value(path: &Path, value: Value) -> Result<TapvidPickle> {
    Ok(TapvidPickle {
        path: path.to_path_buf(),
        videos: records(path, value)?,
    })
}

/// The (name, record) pairs of a dict or list of records.
pub(crate) fn records(path: &Path, value: Value) -> Result<Vec<(String, Value)>> {
    let out: Vec<(String, Value)> = match value {
        Value::Dict(items) => {
            let mut out = Vec::with_capacity(items.len());
            for (k, v) in items {
                let name = match k {
                    Value::Str(s) => s,
                    Value::Bytes(b) => String::from_utf8_lossy(&b).into_owned(),
                    Value::Int(i) => i.to_string(),
                    other => {
                        return Err(Error::format(
                            path,
                            format!("the top-level dict has a {} key", other.type_name()),
                        ))
                    }
                };
                out.push((name, v));
            }
            out
        }
        Value::List(items) | Value::Tuple(items) => items
            .into_iter()
            .enumerate()
            .map(|(i, v)| (format!("video_{i}"), v))
            .collect(),
        other => {
            return Err(Error::format(
                path,
                format!(
                    "expected a dict or list of video records, found a {}",
                    other.type_name()
                ),
            ))
        }
    };
    for (name, rec) in &out {
        if !matches!(rec, Value::Dict(_)) {
            return Err(Error::field(
                path,
                name.as_str(),
                format!("a video record must be a dict, found a {}", rec.type_name()),
            ));
        }
    }
    Ok(out)
}

/// Field `key` of record `name`, as an array.
pub(crate) fn array<'a>(path: &Path, name: &str, rec: &'a Value, key: &str) -> Result<&'a NdArray> {
    match rec.get(key) {
        Some(Value::Array(a)) => Ok(a),
        Some(other) => Err(Error::field(
            path,
            format!("{name}/{key}"),
            format!("expected a numpy array, found a {}", other.type_name()),
        )),
        None => Err(Error::field(path, format!("{name}/{key}"), "missing")),
    }
}

/// Reads `points` `[N, T, 2]` (scaled by `scale` and shifted by `shift`, both (x, y)) and
/// `occluded` `[N, T]` of record `name`, checking them against `t` frames.
pub(crate) fn tracks(
    path: &Path,
    name: &str,
    rec: &Value,
    t: usize,
    scale: (f32, f32),
    shift: f32,
) -> Result<(Array3<f32>, Array2<bool>)> {
    let field = |k: &str| format!("{name}/{k}");
    let p = array(path, name, rec, "points")?;
    let o = array(path, name, rec, "occluded")?;
    if p.shape.len() != 3 || p.shape[2] != 2 || p.shape[1] != t {
        return Err(Error::field(
            path,
            field("points"),
            format!("shape {:?}, expected [N, {t}, 2]", p.shape),
        ));
    }
    let n = p.shape[0];
    if o.shape != [n, t] {
        return Err(Error::field(
            path,
            field("occluded"),
            format!("shape {:?}, expected [{n}, {t}]", o.shape),
        ));
    }
    if !matches!(p.dtype.kind, 'f') {
        return Err(Error::field(
            path,
            field("points"),
            format!("dtype {}, expected float", p.dtype.descr()),
        ));
    }
    if !matches!(o.dtype.kind, 'b' | 'u' | 'i') {
        return Err(Error::field(
            path,
            field("occluded"),
            format!("dtype {}, expected bool", o.dtype.descr()),
        ));
    }
    let mut pts = p.to_f32(path, &field("points"))?;
    for xy in pts.chunks_exact_mut(2) {
        xy[0] = xy[0] * scale.0 + shift;
        xy[1] = xy[1] * scale.1 + shift;
    }
    let occ = o.to_bool(path, &field("occluded"))?;
    let shape_err = |k: &str| Error::field(path, field(k), "inconsistent shape");
    let tracks = Array3::from_shape_vec((n, t, 2), pts).map_err(|_| shape_err("points"))?;
    let occluded = Array2::from_shape_vec((n, t), occ).map_err(|_| shape_err("occluded"))?;
    Ok((tracks, occluded))
}

/// A video with just frames, tracks and occlusion.
pub(crate) fn plain_video(
    name: &str,
    frames: Frames,
    tracks: Array3<f32>,
    occluded: Array2<bool>,
) -> Video {
    Video {
        name: name.to_string(),
        frames,
        tracks,
        occluded,
        valid: None,
        tracks_3d: None,
        points_3d_frame: None,
        intrinsics: None,
        extrinsics_w2c: None,
        dynamic: None,
        queries_txy: None,
    }
}

fn load_video(path: &Path, name: &str, rec: &Value) -> Result<Video> {
    let v = array(path, name, rec, "video")?;
    let field = format!("{name}/video");
    if v.dtype.kind != 'u' || v.dtype.itemsize != 1 {
        return Err(Error::field(
            path,
            field,
            format!(
                "dtype {}, expected uint8 frames (Kinetics-style JPEG bytes need --format kinetics)",
                v.dtype.descr()
            ),
        ));
    }
    let [t, h, w, c] = v.shape[..] else {
        return Err(Error::field(
            path,
            field,
            format!("shape {:?}, expected [T, H, W, 3]", v.shape),
        ));
    };
    if c != 3 || h == 0 || w == 0 || u32::try_from(w).is_err() || u32::try_from(h).is_err() {
        return Err(Error::field(
            path,
            field,
            format!("shape {:?}, expected [T, H, W, 3]", v.shape),
        ));
    }
    let data = match v.raw_c_order() {
        Some(b) => b.clone(),
        None => {
            // A Fortran-ordered video: reorder once into memory.
            let vals = v.to_f32(path, &field)?;
            crate::io::Bytes::owned(vals.into_iter().map(|x| x as u8).collect())
        }
    };
    let frames = Frames::Raw {
        data,
        len: t,
        width: w as u32,
        height: h as u32,
    };
    let (tracks, occluded) = tracks(path, name, rec, t, (w as f32, h as f32), 0.0)?;
    let video = plain_video(name, frames, tracks, occluded);
    video.validate(path)?;
    Ok(video)
}

impl Dataset for TapvidPickle {
    fn format(&self) -> Format {
        Format::TapvidPickle
    }
    fn path(&self) -> &Path {
        &self.path
    }
    fn len(&self) -> usize {
        self.videos.len()
    }
    fn name(&self, i: usize) -> &str {
        self.videos.get(i).map_or("", |(n, _)| n.as_str())
    }
    fn video(&self, i: usize) -> Result<Video> {
        let (name, rec) = self.videos.get(i).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: video {i} requested, the dataset has {}",
                self.path.display(),
                self.videos.len()
            ))
        })?;
        load_video(&self.path, name, rec)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_of_dicts_and_lists() {
        let p = Path::new("x.pkl");
        let rec = || Value::Dict(vec![(Value::Str("video".into()), Value::None)]);
        let r = records(p, Value::List(vec![rec(), rec()])).unwrap();
        let names: Vec<&str> = r.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["video_0", "video_1"]);
        let r = records(p, Value::Dict(vec![(Value::Str("bear".into()), rec())])).unwrap();
        assert_eq!(r[0].0, "bear");
        let e = records(p, Value::List(vec![Value::Int(3)])).unwrap_err();
        assert!(e.to_string().contains("must be a dict"), "{e}");
        assert!(records(p, Value::Int(1)).is_err());
        // `video` present but not an array.
        let e = array(p, "v", &rec(), "video").unwrap_err();
        assert!(e.to_string().contains("numpy array"), "{e}");
        let e = array(p, "v", &rec(), "points").unwrap_err();
        assert!(e.to_string().contains("v/points"), "{e}");
    }
}
