//! Datasets: one abstraction over every point-tracking benchmark we read.
//!
//! A [`Dataset`] is an indexed list of videos, loaded one at a time ([`Dataset::video`]) so a
//! large file is never decoded whole. Each [`Video`] carries its frames (decoded lazily, see
//! [`Frames`]), its ground-truth tracks and occlusion, and whatever optional extras the format
//! provides (3D tracks, intrinsics, camera poses, static/dynamic labels, validity masks).
//!
//! Coordinates: `tracks` are pixels of the stored frames, raster convention (TAP-Vid's):
//! (0, 0) is the top-left corner of the top-left pixel, so pixel (row i, column j) has its
//! centre at (j + 0.5, i + 0.5). Normalised coordinates are these divided by (width, height).

use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3};

use crate::error::{Error, Result};
use crate::io::Bytes;

pub mod egopoints;
pub mod kinetics;
pub mod pointodyssey;
pub mod synth;
pub mod tapvid3d;
pub mod tapvid_pickle;

/// The frames of one video, decoded on demand.
#[derive(Clone, Debug)]
pub enum Frames {
    /// Raw RGB8, `[T, H, W, 3]` contiguous (a numpy uint8 array, possibly memory-mapped).
    Raw {
        data: Bytes,
        len: usize,
        width: u32,
        height: u32,
    },
    /// One encoded image (JPEG or PNG) per frame.
    Encoded {
        images: Vec<Bytes>,
        width: u32,
        height: u32,
    },
    /// One image file per frame.
    Files {
        paths: Vec<PathBuf>,
        width: u32,
        height: u32,
    },
}

impl Frames {
    /// Number of frames.
    pub fn len(&self) -> usize {
        match self {
            Frames::Raw { len, .. } => *len,
            Frames::Encoded { images, .. } => images.len(),
            Frames::Files { paths, .. } => paths.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// (width, height) of every frame.
    pub fn size(&self) -> (u32, u32) {
        match self {
            Frames::Raw { width, height, .. }
            | Frames::Encoded { width, height, .. }
            | Frames::Files { width, height, .. } => (*width, *height),
        }
    }

    /// Decodes frame `t` to RGB8. `source` names the dataset file in errors.
    pub fn get(&self, t: usize, source: &Path) -> Result<image::RgbImage> {
        let n = self.len();
        if t >= n {
            return Err(Error::Invalid(format!(
                "{}: frame {t} requested, the video has {n}",
                source.display()
            )));
        }
        let (w, h) = self.size();
        let img = match self {
            Frames::Raw { data, .. } => {
                let stride = w as usize * h as usize * 3;
                let bytes = data
                    .get(t * stride..(t + 1) * stride)
                    .ok_or_else(|| Error::field(source, "video", "frame data truncated"))?;
                image::RgbImage::from_raw(w, h, bytes.to_vec())
                    .ok_or_else(|| Error::field(source, "video", "frame data truncated"))?
            }
            Frames::Encoded { images, .. } => crate::io::imageio::decode_rgb(&images[t])
                .map_err(|e| Error::field(source, format!("video[{t}]"), e))?,
            Frames::Files { paths, .. } => crate::io::imageio::read_rgb(&paths[t])?,
        };
        if img.dimensions() != (w, h) {
            return Err(Error::field(
                source,
                format!("video[{t}]"),
                format!(
                    "frame is {}x{}, the video's other frames are {w}x{h}",
                    img.width(),
                    img.height()
                ),
            ));
        }
        Ok(img)
    }
}

/// One video with its ground truth.
#[derive(Clone, Debug)]
pub struct Video {
    /// Name, unique within the dataset (`video_0`, ... for list-style pickles).
    pub name: String,
    pub frames: Frames,
    /// `[N, T, 2]` (x, y) in pixels of the stored frames, raster convention (module docs).
    pub tracks: Array3<f32>,
    /// `[N, T]`, true where the point is occluded or outside the frame.
    pub occluded: Array2<bool>,
    /// `[N, T]`, where the format marks annotations as valid (PointOdyssey, EgoPoints).
    pub valid: Option<Array2<bool>>,
    /// `[N, T, 3]` 3D positions (camera frame for TAP-Vid-3D, world frame for synth and
    /// PointOdyssey; see `points_3d_frame`).
    pub tracks_3d: Option<Array3<f32>>,
    /// Which frame `tracks_3d` is expressed in.
    pub points_3d_frame: Option<PointsFrame>,
    /// Per-frame intrinsics (fx, fy, cx, cy) in pixels of the stored frames.
    pub intrinsics: Option<Vec<[f32; 4]>>,
    /// Per-frame world-to-camera 4x4 (row-major), OpenCV axes.
    pub extrinsics_w2c: Option<Vec<[[f32; 4]; 4]>>,
    /// Per track: true for points on moving objects.
    pub dynamic: Option<Vec<bool>>,
    /// Query points the dataset prescribes, `[M, 3]` as (t, x, y) pixels (TAP-Vid-3D).
    pub queries_txy: Option<Array2<f32>>,
}

/// The coordinate frame of a video's 3D tracks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PointsFrame {
    /// Each frame's own camera frame.
    Camera,
    /// A fixed world frame (camera poses in `extrinsics_w2c`).
    World,
}

impl Video {
    /// Number of tracks.
    pub fn num_tracks(&self) -> usize {
        self.tracks.shape()[0]
    }

    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.tracks.shape()[1]
    }

    /// Checks the invariants every reader must establish: shapes agree with each other and
    /// with the frames, coordinates of visible points are finite. `source` names the file.
    pub fn validate(&self, source: &Path) -> Result<()> {
        let (n, t) = (self.tracks.shape()[0], self.tracks.shape()[1]);
        let f =
            |field: &str, msg: String| Error::field(source, format!("{}/{field}", self.name), msg);
        if self.tracks.shape()[2] != 2 {
            return Err(f(
                "tracks",
                format!("shape {:?}, expected [N, T, 2]", self.tracks.shape()),
            ));
        }
        if self.occluded.shape() != [n, t] {
            return Err(f(
                "occluded",
                format!(
                    "shape {:?}, tracks are [{n}, {t}, 2]",
                    self.occluded.shape()
                ),
            ));
        }
        if self.frames.len() != t {
            return Err(f(
                "video",
                format!("{} frames, tracks have {t}", self.frames.len()),
            ));
        }
        if t == 0 {
            return Err(f("video", "the video has no frames".into()));
        }
        if let Some(v) = &self.valid {
            if v.shape() != [n, t] {
                return Err(f(
                    "valid",
                    format!("shape {:?}, expected [{n}, {t}]", v.shape()),
                ));
            }
        }
        if let Some(p) = &self.tracks_3d {
            if p.shape() != [n, t, 3] {
                return Err(f(
                    "tracks_3d",
                    format!("shape {:?}, expected [{n}, {t}, 3]", p.shape()),
                ));
            }
        }
        if let Some(k) = &self.intrinsics {
            if k.len() != t {
                return Err(f(
                    "intrinsics",
                    format!("{} entries, expected {t}", k.len()),
                ));
            }
        }
        if let Some(e) = &self.extrinsics_w2c {
            if e.len() != t {
                return Err(f(
                    "extrinsics",
                    format!("{} entries, expected {t}", e.len()),
                ));
            }
        }
        if let Some(d) = &self.dynamic {
            if d.len() != n {
                return Err(f("dynamic", format!("{} labels, expected {n}", d.len())));
            }
        }
        for i in 0..n {
            for j in 0..t {
                if !self.occluded[[i, j]]
                    && (!self.tracks[[i, j, 0]].is_finite() || !self.tracks[[i, j, 1]].is_finite())
                {
                    return Err(f(
                        "tracks",
                        format!(
                            "track {i} frame {j} is visible but its coordinates are not finite"
                        ),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// The dataset formats we read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// Detect from the path (file extension, folder contents, pickle contents).
    Auto,
    /// TAP-Vid DAVIS / RGB-Stacking / RoboTAP pickles (dict or list of records).
    TapvidPickle,
    /// TAP-Vid Kinetics pickle shards (JPEG bytes).
    Kinetics,
    /// EgoPoints sequence folders.
    Egopoints,
    /// PointOdyssey sequence folders.
    Pointodyssey,
    /// TAP-Vid-3D npz clips (a file or a folder of them).
    Tapvid3d,
    /// Our synthetic benchmark (`pointst3r synth`).
    Synth,
}

/// A dataset: an indexed list of videos, each loaded on demand.
pub trait Dataset: Send + Sync {
    /// The format that was read.
    fn format(&self) -> Format;
    /// The path the dataset was opened from (used in error messages).
    fn path(&self) -> &Path;
    /// Number of videos.
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Name of video `i`.
    fn name(&self, i: usize) -> &str;
    /// Loads video `i` (validated with [`Video::validate`]).
    fn video(&self, i: usize) -> Result<Video>;
}

/// Opens the dataset at `path` in `format` ([`Format::Auto`]: see [`detect`]).
pub fn open(path: &Path, format: Format) -> Result<Box<dyn Dataset>> {
    let format = match format {
        Format::Auto => detect(path)?,
        f => f,
    };
    match format {
        Format::Auto => Err(Error::Invalid(format!(
            "{}: could not detect the dataset format",
            path.display()
        ))),
        Format::TapvidPickle => tapvid_pickle::open(path),
        Format::Kinetics => kinetics::open(path),
        Format::Egopoints => egopoints::open(path),
        Format::Pointodyssey => pointodyssey::open(path),
        Format::Tapvid3d => tapvid3d::open(path),
        Format::Synth => synth::open(path),
    }
}

/// Whether the `.npz` at `p` is a TAP-Vid-3D clip (has `tracks_XYZ`).
fn is_tapvid3d_clip(p: &Path) -> bool {
    crate::io::npz::NpzReader::open(p)
        .map(|z| z.contains("tracks_XYZ") || z.contains("tracks_xyz"))
        .unwrap_or(false)
}

/// Tells the format of the dataset at `path` from its extension and contents:
/// a `.pkl` is unpickled (memory-mapped, frames not decoded) to tell a Kinetics shard (JPEG
/// bytes) from a DAVIS / RGB-Stacking / RoboTAP pickle (uint8 frames); a folder with
/// `dataset.json` is our synthetic benchmark; a folder (of folders) with `annot.npz` is
/// EgoPoints, with `anno.npz` PointOdyssey; an `.npz` with `tracks_XYZ`, or a folder of them,
/// TAP-Vid-3D; a folder of `.pkl` shards, Kinetics.
pub fn detect(path: &Path) -> Result<Format> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    let ext = |p: &Path, e: &str| p.extension().is_some_and(|x| x.eq_ignore_ascii_case(e));
    if meta.is_file() {
        if path.file_name().is_some_and(|n| n == "dataset.json") {
            return Ok(Format::Synth);
        }
        if ext(path, "pkl") || ext(path, "pickle") {
            let v = crate::io::pickle::load(path)?;
            return Ok(if crate::io::pickle::looks_like_kinetics(&v) {
                Format::Kinetics
            } else {
                Format::TapvidPickle
            });
        }
        if ext(path, "npz") {
            if is_tapvid3d_clip(path) {
                return Ok(Format::Tapvid3d);
            }
            return Err(Error::format(
                path,
                "an .npz without `tracks_XYZ` (open EgoPoints / PointOdyssey sequences by \
                 their folder)",
            ));
        }
        return Err(Error::format(
            path,
            "unknown dataset file type (expected .pkl or .npz, or a folder)",
        ));
    }
    if synth::looks_like(path) || path.join("dataset.json").is_file() {
        return Ok(Format::Synth);
    }
    if path.join("annot.npz").is_file() {
        return Ok(Format::Egopoints);
    }
    if path.join("anno.npz").is_file() {
        return Ok(Format::Pointodyssey);
    }
    let mut entries: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| Error::io(path, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    if entries.iter().any(|p| p.join("annot.npz").is_file()) {
        return Ok(Format::Egopoints);
    }
    if entries.iter().any(|p| p.join("anno.npz").is_file()) {
        return Ok(Format::Pointodyssey);
    }
    if let Some(p) = entries.iter().find(|p| ext(p, "npz") && p.is_file()) {
        if is_tapvid3d_clip(p) {
            return Ok(Format::Tapvid3d);
        }
    }
    if let Some(p) = entries.iter().find(|p| ext(p, "pkl") && p.is_file()) {
        if crate::io::pickle::looks_like_kinetics(&crate::io::pickle::load(p)?) {
            return Ok(Format::Kinetics);
        }
        return Err(Error::format(
            path,
            "a folder of TAP-Vid DAVIS / RGB-Stacking / RoboTAP pickles: open one file",
        ));
    }
    Err(Error::format(
        path,
        "could not detect the dataset format of this folder (pass --format)",
    ))
}
