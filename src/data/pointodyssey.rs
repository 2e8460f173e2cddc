//! PointOdyssey sequences: `<seq>/anno.npz` + `<seq>/rgbs/rgb_%05d.jpg` (from 0).
//!
//! `anno.npz` holds `trajs_2d` `[S, N, 2]` pixels, `trajs_3d` `[S, N, 3]` world coordinates,
//! `visibs` `[S, N]`, `valids` `[S, N]`, `intrinsics` `[S, 3, 3]` and `extrinsics` `[S, 4, 4]`
//! (world-to-camera, as pips2 reads them: `cams_T_world`). Coordinates are kept as stored.
//! `occluded` = not (visible and valid); `valid` carries `valids`.
//!
//! The path is one sequence folder or a folder of them.

use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3, ArrayD, Axis, Ix3};

use super::{Dataset, Format, Frames, PointsFrame, Video};
use crate::error::{Error, Result};
use crate::io::npz::{Kind, NpzReader};

/// The sequence folders under `root` that hold `anno_name`, sorted; `root` itself if it does.
pub(crate) fn seq_folders(root: &Path, anno_name: &str) -> Result<Vec<PathBuf>> {
    if root.join(anno_name).is_file() {
        return Ok(vec![root.to_path_buf()]);
    }
    let mut seqs = Vec::new();
    for e in std::fs::read_dir(root).map_err(|e| Error::io(root, e))? {
        let p = e.map_err(|e| Error::io(root, e))?.path();
        if p.join(anno_name).is_file() {
            seqs.push(p);
        }
    }
    seqs.sort();
    if seqs.is_empty() {
        return Err(Error::format(
            root,
            format!("no sequence folder with {anno_name} here"),
        ));
    }
    Ok(seqs)
}

/// The name of a sequence folder.
pub(crate) fn seq_name(p: &Path) -> String {
    p.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| p.display().to_string())
}

/// Reads `key` as a mask: bool, or any number (non-zero is true).
pub(crate) fn read_mask(npz: &mut NpzReader, key: &str, ndim: usize) -> Result<ArrayD<bool>> {
    let a = npz.read(key)?;
    if a.shape.len() != ndim {
        return Err(Error::field(
            npz.path(),
            key,
            format!("shape {:?}, expected {ndim} dimensions", a.shape),
        ));
    }
    match a.dtype.kind {
        Kind::Float => Ok(a
            .to_f32()
            .map_err(|m| Error::field(npz.path(), key, m))?
            .mapv(|v| v != 0.0)),
        Kind::Int | Kind::Uint => Ok(a
            .to_f64()
            .map_err(|m| Error::field(npz.path(), key, m))?
            .mapv(|v| v != 0.0)),
        _ => a.to_bool().map_err(|m| Error::field(npz.path(), key, m)),
    }
}

/// Checks that `a` has shape `want` (`None` = any size).
pub(crate) fn check_shape<T>(
    path: &Path,
    key: &str,
    a: &ArrayD<T>,
    want: &[Option<usize>],
) -> Result<()> {
    let ok = a.ndim() == want.len()
        && a.shape()
            .iter()
            .zip(want)
            .all(|(&d, w)| w.is_none_or(|w| w == d));
    if ok {
        return Ok(());
    }
    let w: Vec<String> = want
        .iter()
        .map(|w| w.map_or_else(|| "_".to_string(), |w| w.to_string()))
        .collect();
    Err(Error::field(
        path,
        key,
        format!("shape {:?}, expected [{}]", a.shape(), w.join(", ")),
    ))
}

/// `[T, N, k]` to `[N, T, k]`.
pub(crate) fn tn_to_nt(a: ArrayD<f32>, path: &Path, key: &str) -> Result<Array3<f32>> {
    let a = a
        .into_dimensionality::<Ix3>()
        .map_err(|_| Error::field(path, key, "expected 3 dimensions"))?;
    Ok(a.permuted_axes([1, 0, 2]).as_standard_layout().into_owned())
}

/// `[T, N]` to `[N, T]`.
pub(crate) fn tn_to_nt_mask(a: ArrayD<bool>, path: &Path, key: &str) -> Result<Array2<bool>> {
    let a = a
        .into_dimensionality::<ndarray::Ix2>()
        .map_err(|_| Error::field(path, key, "expected 2 dimensions"))?;
    Ok(a.reversed_axes().as_standard_layout().into_owned())
}

/// 4x4 matrices from a `[T, 4, 4]` array.
pub(crate) fn matrices(a: &ArrayD<f32>) -> Vec<[[f32; 4]; 4]> {
    a.axis_iter(Axis(0))
        .map(|m| {
            let mut out = [[0f32; 4]; 4];
            for (i, row) in out.iter_mut().enumerate() {
                for (j, x) in row.iter_mut().enumerate() {
                    *x = m[[i, j]];
                }
            }
            out
        })
        .collect()
}

/// Frame files `dir/name(t)` for t in 0..count, checked to exist, and their size.
pub(crate) fn frame_files(
    dir: &Path,
    count: usize,
    name: impl Fn(usize) -> String,
) -> Result<Frames> {
    let mut paths = Vec::with_capacity(count);
    for t in 0..count {
        let p = dir.join(name(t));
        if !p.is_file() {
            return Err(Error::format(
                &p,
                format!("frame {t} of {count} is missing"),
            ));
        }
        paths.push(p);
    }
    let (width, height) = match paths.first() {
        Some(p) => image::image_dimensions(p).map_err(|e| Error::format(p, e.to_string()))?,
        None => (0, 0),
    };
    Ok(Frames::Files {
        paths,
        width,
        height,
    })
}

/// A PointOdyssey sequence or folder of sequences.
pub struct PointOdyssey {
    path: PathBuf,
    seqs: Vec<PathBuf>,
    names: Vec<String>,
}

/// Opens a sequence folder or a folder of sequences.
pub fn open(path: &Path) -> Result<Box<dyn Dataset>> {
    let seqs = seq_folders(path, "anno.npz")?;
    let names = seqs.iter().map(|s| seq_name(s)).collect();
    Ok(Box::new(PointOdyssey {
        path: path.to_path_buf(),
        seqs,
        names,
    }))
}

fn load(seq: &Path, name: &str) -> Result<Video> {
    let file = seq.join("anno.npz");
    let mut z = NpzReader::open(&file)?;
    let trajs = z.read_f32("trajs_2d", 3)?;
    check_shape(&file, "trajs_2d", &trajs, &[None, None, Some(2)])?;
    let (t, n) = (trajs.shape()[0], trajs.shape()[1]);
    let visibs = read_mask(&mut z, "visibs", 2)?;
    check_shape(&file, "visibs", &visibs, &[Some(t), Some(n)])?;
    let valids = if z.contains("valids") {
        let v = read_mask(&mut z, "valids", 2)?;
        check_shape(&file, "valids", &v, &[Some(t), Some(n)])?;
        Some(tn_to_nt_mask(v, &file, "valids")?)
    } else {
        None
    };
    let mut occluded = tn_to_nt_mask(visibs, &file, "visibs")?.mapv(|v| !v);
    if let Some(v) = &valids {
        occluded.zip_mut_with(v, |o, &ok| *o = *o || !ok);
    }
    let tracks_3d = if z.contains("trajs_3d") {
        let a = z.read_f32("trajs_3d", 3)?;
        check_shape(&file, "trajs_3d", &a, &[Some(t), Some(n), Some(3)])?;
        Some(tn_to_nt(a, &file, "trajs_3d")?)
    } else {
        None
    };
    let intrinsics = if z.contains("intrinsics") {
        let k = z.read_f32("intrinsics", 3)?;
        check_shape(&file, "intrinsics", &k, &[Some(t), Some(3), Some(3)])?;
        Some(
            k.axis_iter(Axis(0))
                .map(|m| [m[[0, 0]], m[[1, 1]], m[[0, 2]], m[[1, 2]]])
                .collect(),
        )
    } else {
        None
    };
    let extrinsics_w2c = if z.contains("extrinsics") {
        let e = z.read_f32("extrinsics", 3)?;
        check_shape(&file, "extrinsics", &e, &[Some(t), Some(4), Some(4)])?;
        Some(matrices(&e))
    } else {
        None
    };
    let frames = frame_files(&seq.join("rgbs"), t, |i| format!("rgb_{i:05}.jpg"))?;
    let video = Video {
        name: name.to_string(),
        frames,
        tracks: tn_to_nt(trajs, &file, "trajs_2d")?,
        occluded,
        valid: valids,
        points_3d_frame: tracks_3d.as_ref().map(|_| PointsFrame::World),
        tracks_3d,
        intrinsics,
        extrinsics_w2c,
        dynamic: None,
        queries_txy: None,
    };
    video.validate(&file)?;
    Ok(video)
}

impl Dataset for PointOdyssey {
    fn format(&self) -> Format {
        Format::Pointodyssey
    }
    fn path(&self) -> &Path {
        &self.path
    }
    fn len(&self) -> usize {
        self.seqs.len()
    }
    fn name(&self, i: usize) -> &str {
        self.names.get(i).map_or("", |s| s.as_str())
    }
    fn video(&self, i: usize) -> Result<Video> {
        let seq = self.seqs.get(i).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: video {i} requested, the dataset has {}",
                self.path.display(),
                self.seqs.len()
            ))
        })?;
        load(seq, &self.names[i])
    }
}
