//! TAP-Vid-3D clips: one `<clip>.npz` per video (the path is a clip or a folder of them).
//!
//! Keys: `images_jpeg_bytes` `[T]` (dtype `S`), `queries_xyt` `[N, 3]` as (x, y, t) with x, y
//! in pixels, `tracks_XYZ` `[T, N, 3]` metres in each frame's camera frame, `visibility` bool
//! `[T, N]`, `fx_fy_cx_cy` `[4]` and, from some sources, `extrinsics_w2c` `[T, 4, 4]`.
//! The 2D tracks are the projections `(fx X / Z + cx, fy Y / Z + cy)` (tapnet's
//! `project_points_to_video_frame`); points with Z <= 0 get NaN and are marked occluded.

use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3, Axis};

use super::kinetics::encoded_size;
use super::pointodyssey::{check_shape, matrices, read_mask, tn_to_nt, tn_to_nt_mask};
use super::{Dataset, Format, Frames, PointsFrame, Video};
use crate::error::{Error, Result};
use crate::io::npz::NpzReader;

/// A TAP-Vid-3D clip or folder of clips.
pub struct TapVid3d {
    path: PathBuf,
    clips: Vec<PathBuf>,
    names: Vec<String>,
}

/// Opens a clip (`.npz`) or a folder of clips.
pub fn open(path: &Path) -> Result<Box<dyn Dataset>> {
    let clips = if path.is_dir() {
        let mut v = Vec::new();
        for e in std::fs::read_dir(path).map_err(|e| Error::io(path, e))? {
            let p = e.map_err(|e| Error::io(path, e))?.path();
            if p.extension().is_some_and(|x| x == "npz") && p.is_file() {
                v.push(p);
            }
        }
        v.sort();
        if v.is_empty() {
            return Err(Error::format(path, "no .npz clips in this folder"));
        }
        v
    } else {
        vec![path.to_path_buf()]
    };
    let names = clips
        .iter()
        .map(|p| {
            p.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    Ok(Box::new(TapVid3d {
        path: path.to_path_buf(),
        clips,
        names,
    }))
}

/// The first of `keys` that the archive holds.
fn key_of<'a>(z: &NpzReader, keys: &[&'a str]) -> Result<&'a str> {
    keys.iter()
        .copied()
        .find(|k| z.contains(k))
        .ok_or_else(|| Error::field(z.path(), keys[0], "missing from the archive"))
}

fn load(file: &Path, name: &str) -> Result<Video> {
    let mut z = NpzReader::open(file)?;
    let images = z.read_byte_strings("images_jpeg_bytes")?;
    let t = images.len();
    let first = images
        .first()
        .ok_or_else(|| Error::field(file, "images_jpeg_bytes", "the clip has no frames"))?;
    let (width, height) = encoded_size(file, "images_jpeg_bytes[0]", first)?;

    let xyz_key = key_of(&z, &["tracks_XYZ", "tracks_xyz"])?;
    let xyz = z.read_f32(xyz_key, 3)?;
    check_shape(file, xyz_key, &xyz, &[Some(t), None, Some(3)])?;
    let n = xyz.shape()[1];
    let vis = read_mask(&mut z, "visibility", 2)?;
    check_shape(file, "visibility", &vis, &[Some(t), Some(n)])?;
    let k_key = key_of(&z, &["fx_fy_cx_cy", "intrinsics"])?;
    let k = z.read_f32(k_key, 1)?;
    check_shape(file, k_key, &k, &[Some(4)])?;
    let (fx, fy, cx, cy) = (k[[0]], k[[1]], k[[2]], k[[3]]);
    let q = z.read_f32("queries_xyt", 2)?;
    check_shape(file, "queries_xyt", &q, &[Some(n), Some(3)])?;
    let mut queries = Array2::<f32>::zeros((n, 3));
    for (i, row) in q.axis_iter(Axis(0)).enumerate() {
        queries[[i, 0]] = row[2];
        queries[[i, 1]] = row[0];
        queries[[i, 2]] = row[1];
    }
    let extrinsics_w2c = if z.contains("extrinsics_w2c") {
        let e = z.read_f32("extrinsics_w2c", 3)?;
        check_shape(file, "extrinsics_w2c", &e, &[Some(t), Some(4), Some(4)])?;
        Some(matrices(&e))
    } else {
        None
    };

    let tracks_3d = tn_to_nt(xyz, file, xyz_key)?;
    let mut occluded = tn_to_nt_mask(vis, file, "visibility")?.mapv(|v| !v);
    let mut tracks = Array3::<f32>::zeros((n, t, 2));
    for i in 0..n {
        for j in 0..t {
            let (x, y, zc) = (
                tracks_3d[[i, j, 0]],
                tracks_3d[[i, j, 1]],
                tracks_3d[[i, j, 2]],
            );
            if zc > 0.0 {
                tracks[[i, j, 0]] = fx * x / zc + cx;
                tracks[[i, j, 1]] = fy * y / zc + cy;
            } else {
                tracks[[i, j, 0]] = f32::NAN;
                tracks[[i, j, 1]] = f32::NAN;
                occluded[[i, j]] = true;
            }
        }
    }
    let video = Video {
        name: name.to_string(),
        frames: Frames::Encoded {
            images,
            width,
            height,
        },
        tracks,
        occluded,
        valid: None,
        tracks_3d: Some(tracks_3d),
        points_3d_frame: Some(PointsFrame::Camera),
        intrinsics: Some(vec![[fx, fy, cx, cy]; t]),
        extrinsics_w2c,
        dynamic: None,
        queries_txy: Some(queries),
    };
    video.validate(file)?;
    Ok(video)
}

impl Dataset for TapVid3d {
    fn format(&self) -> Format {
        Format::Tapvid3d
    }
    fn path(&self) -> &Path {
        &self.path
    }
    fn len(&self) -> usize {
        self.clips.len()
    }
    fn name(&self, i: usize) -> &str {
        self.names.get(i).map_or("", |s| s.as_str())
    }
    fn video(&self, i: usize) -> Result<Video> {
        let clip = self.clips.get(i).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: video {i} requested, the dataset has {}",
                self.path.display(),
                self.clips.len()
            ))
        })?;
        load(clip, &self.names[i])
    }
}
