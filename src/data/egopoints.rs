//! EgoPoints sequences: `<seq>/annot.npz` + `<seq>/rgbs/frame_%010d.jpg` (numbered from 1).
//!
//! `annot.npz` holds, with S frames and N tracks (as EgoPoints' own loader reads them):
//! `trajs_2d` `[S, N, 2]` pixels, and masks `[S, N]` `valids`, `visibs`, `vis_valids`,
//! `out_of_view`, `occluded` (bool or numbers, non-zero is true); optionally
//! `dynamic_obj_tracks` (per track, or the indices of the dynamic tracks).
//! Coordinates are kept as stored. In [`Video`]: `occluded` = not (visible and valid),
//! `valid` = `valids`, `dynamic` from `dynamic_obj_tracks`. The masks that have no place in
//! `Video` (`vis_valids`, `out_of_view`, EgoPoints' own `occluded`) come from [`extras`].
//!
//! The path is one sequence folder or a folder of them.

use std::path::{Path, PathBuf};

use ndarray::Array2;

use super::pointodyssey::{
    check_shape, frame_files, read_mask, seq_folders, seq_name, tn_to_nt, tn_to_nt_mask,
};
use super::{Dataset, Format, Video};
use crate::error::{Error, Result};
use crate::io::npz::NpzReader;

/// An EgoPoints sequence or folder of sequences.
pub struct EgoPoints {
    path: PathBuf,
    seqs: Vec<PathBuf>,
    names: Vec<String>,
}

/// The EgoPoints masks that [`Video`] has no field for, each `[N, T]`.
#[derive(Clone, Debug)]
pub struct EgoExtras {
    /// Where the visibility label is valid (EgoPoints masks its OA with it).
    pub vis_valid: Array2<bool>,
    /// The point is outside the frame.
    pub out_of_view: Array2<bool>,
    /// EgoPoints' own `occluded`: inside the frame but hidden.
    pub occluded_in_view: Array2<bool>,
}

/// Opens a sequence folder or a folder of sequences.
pub fn open(path: &Path) -> Result<Box<dyn Dataset>> {
    Ok(Box::new(open_egopoints(path)?))
}

/// Like [`open`], keeping the concrete type (for [`EgoPoints::extras`]).
pub fn open_egopoints(path: &Path) -> Result<EgoPoints> {
    let seqs = seq_folders(path, "annot.npz")?;
    let names = seqs.iter().map(|s| seq_name(s)).collect();
    Ok(EgoPoints {
        path: path.to_path_buf(),
        seqs,
        names,
    })
}

fn mask_nt(z: &mut NpzReader, key: &str, t: usize, n: usize) -> Result<Array2<bool>> {
    let m = read_mask(z, key, 2)?;
    check_shape(z.path(), key, &m, &[Some(t), Some(n)])?;
    tn_to_nt_mask(m, z.path(), key)
}

fn dims(z: &mut NpzReader) -> Result<(usize, usize)> {
    let a = z.read("trajs_2d")?;
    match a.shape[..] {
        [t, n, 2] => Ok((t, n)),
        _ => Err(Error::field(
            z.path(),
            "trajs_2d",
            format!("shape {:?}, expected [S, N, 2]", a.shape),
        )),
    }
}

fn dynamic(z: &mut NpzReader, n: usize) -> Result<Option<Vec<bool>>> {
    let key = "dynamic_obj_tracks";
    if !z.contains(key) {
        return Ok(None);
    }
    let a = z.read(key)?;
    let path = z.path().to_path_buf();
    let vals = a
        .to_f64()
        .map_err(|m| Error::field(&path, key, m))?
        .into_raw_vec_and_offset()
        .0;
    if a.shape.len() == 1 && vals.len() == n && vals.iter().all(|&v| v == 0.0 || v == 1.0) {
        return Ok(Some(vals.iter().map(|&v| v != 0.0).collect()));
    }
    if a.shape.len() == 1 && a.dtype.kind != crate::io::npz::Kind::Float {
        // Indices of the dynamic tracks.
        let mut d = vec![false; n];
        for &v in &vals {
            let i = v as usize;
            if v < 0.0 || i >= n {
                return Err(Error::field(
                    &path,
                    key,
                    format!("track index {v} out of range (N = {n})"),
                ));
            }
            d[i] = true;
        }
        return Ok(Some(d));
    }
    Err(Error::field(
        &path,
        key,
        format!(
            "shape {:?}, expected [{n}] labels or track indices",
            a.shape
        ),
    ))
}

impl EgoPoints {
    fn seq(&self, i: usize) -> Result<&Path> {
        self.seqs.get(i).map(|p| p.as_path()).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: video {i} requested, the dataset has {}",
                self.path.display(),
                self.seqs.len()
            ))
        })
    }

    /// The masks of video `i` that [`Video`] does not carry.
    pub fn extras(&self, i: usize) -> Result<EgoExtras> {
        let file = self.seq(i)?.join("annot.npz");
        let mut z = NpzReader::open(&file)?;
        let (t, n) = dims(&mut z)?;
        Ok(EgoExtras {
            vis_valid: mask_nt(&mut z, "vis_valids", t, n)?,
            out_of_view: mask_nt(&mut z, "out_of_view", t, n)?,
            occluded_in_view: mask_nt(&mut z, "occluded", t, n)?,
        })
    }
}

fn load(seq: &Path, name: &str) -> Result<Video> {
    let file = seq.join("annot.npz");
    let mut z = NpzReader::open(&file)?;
    let (t, n) = dims(&mut z)?;
    let trajs = z.read_f32("trajs_2d", 3)?;
    let visibs = mask_nt(&mut z, "visibs", t, n)?;
    let valids = mask_nt(&mut z, "valids", t, n)?;
    let mut occluded = visibs.mapv(|v| !v);
    occluded.zip_mut_with(&valids, |o, &ok| *o = *o || !ok);
    let dynamic = dynamic(&mut z, n)?;
    let frames = frame_files(&seq.join("rgbs"), t, |i| format!("frame_{:010}.jpg", i + 1))?;
    let video = Video {
        name: name.to_string(),
        frames,
        tracks: tn_to_nt(trajs, &file, "trajs_2d")?,
        occluded,
        valid: Some(valids),
        tracks_3d: None,
        points_3d_frame: None,
        intrinsics: None,
        extrinsics_w2c: None,
        dynamic,
        queries_txy: None,
    };
    video.validate(&file)?;
    Ok(video)
}

impl Dataset for EgoPoints {
    fn format(&self) -> Format {
        Format::Egopoints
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
        let seq = self.seq(i)?;
        load(seq, &self.names[i])
    }
}
