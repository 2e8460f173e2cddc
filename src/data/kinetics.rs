//! TAP-Vid Kinetics pickle shards (`NNNN_of_0010.pkl`).
//!
//! A shard is a list of records (tapnet's reader also accepts a dict), each a dict with
//! `video` = one JPEG per frame (a numpy `S<n>` array, an object array of bytes, or a plain
//! list of bytes), `points` float64 `[N, T, 2]` and `occluded` bool `[N, T]`.
//!
//! Coordinates: tapnet's `generate_tapvid.py` writes `points = (x * W - 0.5) / W` (and the
//! same for y with H), where `x` is the CSV annotation in [0, 1]; its evaluation reader then
//! only multiplies by (W, H). We undo the shift: `pixel = points * W + 0.5`, which is the CSV
//! annotation times the frame size, i.e. the raster convention of the other TAP-Vid sets.
//!
//! The path is one shard or a folder of `*.pkl` shards. Videos of a single shard are named
//! `video_0`, `video_1`, ...; from a folder, `<shard stem>/video_<i>`.

use std::path::{Path, PathBuf};

use super::tapvid_pickle::{plain_video, records, tracks};
use super::{Bytes, Dataset, Format, Frames, Video};
use crate::error::{Error, Result};
use crate::io::pickle::{self, Value};

/// The half-pixel shift tapnet's `generate_tapvid.py` applies (and we undo).
pub const KINETICS_SHIFT: f32 = 0.5;

struct Entry {
    file: usize,
    name: String,
    record: Value,
}

/// A TAP-Vid Kinetics shard or folder of shards.
pub struct Kinetics {
    path: PathBuf,
    files: Vec<PathBuf>,
    videos: Vec<Entry>,
}

/// The `*.pkl` files of a folder, sorted, or the file itself.
fn shard_files(path: &Path) -> Result<Vec<PathBuf>> {
    if !path.is_dir() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut files = Vec::new();
    for e in std::fs::read_dir(path).map_err(|e| Error::io(path, e))? {
        let p = e.map_err(|e| Error::io(path, e))?.path();
        if p.extension().is_some_and(|x| x == "pkl") && p.is_file() {
            files.push(p);
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(Error::format(path, "no .pkl shards in this folder"));
    }
    Ok(files)
}

/// Opens a shard or a folder of shards.
pub fn open(path: &Path) -> Result<Box<dyn Dataset>> {
    let files = shard_files(path)?;
    let folder = path.is_dir();
    let mut videos = Vec::new();
    for (fi, f) in files.iter().enumerate() {
        let stem = f
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        for (name, record) in records(f, pickle::load(f)?)? {
            let name = if folder {
                format!("{stem}/{name}")
            } else {
                name
            };
            videos.push(Entry {
                file: fi,
                name,
                record,
            });
        }
    }
    Ok(Box::new(Kinetics {
        path: path.to_path_buf(),
        files,
        videos,
    }))
}

/// The encoded frames of a record's `video`.
pub(crate) fn jpeg_frames(path: &Path, field: &str, v: &Value) -> Result<Vec<Bytes>> {
    match v {
        Value::Array(a) => {
            if a.shape.len() != 1 {
                return Err(Error::field(
                    path,
                    field,
                    format!("shape {:?}, expected [T] encoded frames", a.shape),
                ));
            }
            a.byte_strings(path, field)
        }
        Value::List(items) | Value::Tuple(items) => items
            .iter()
            .enumerate()
            .map(|(i, x)| match x {
                Value::Bytes(b) => Ok(b.clone()),
                other => Err(Error::field(
                    path,
                    format!("{field}[{i}]"),
                    format!("expected JPEG bytes, found a {}", other.type_name()),
                )),
            })
            .collect(),
        other => Err(Error::field(
            path,
            field,
            format!("expected encoded frames, found a {}", other.type_name()),
        )),
    }
}

/// (width, height) of an encoded image, from its header.
pub(crate) fn encoded_size(path: &Path, field: &str, img: &[u8]) -> Result<(u32, u32)> {
    crate::io::imageio::decoded_size(img).map_err(|e| Error::field(path, field, e))
}

fn load_video(path: &Path, name: &str, rec: &Value) -> Result<Video> {
    let field = format!("{name}/video");
    let v = rec
        .get("video")
        .ok_or_else(|| Error::field(path, &field, "missing"))?;
    let images = jpeg_frames(path, &field, v)?;
    let first = images
        .first()
        .ok_or_else(|| Error::field(path, &field, "the video has no frames"))?;
    let (w, h) = encoded_size(path, &format!("{field}[0]"), first)?;
    let (tracks, occluded) = tracks(
        path,
        name,
        rec,
        images.len(),
        (w as f32, h as f32),
        KINETICS_SHIFT,
    )?;
    let frames = Frames::Encoded {
        images,
        width: w,
        height: h,
    };
    let video = plain_video(name, frames, tracks, occluded);
    video.validate(path)?;
    Ok(video)
}

impl Dataset for Kinetics {
    fn format(&self) -> Format {
        Format::Kinetics
    }
    fn path(&self) -> &Path {
        &self.path
    }
    fn len(&self) -> usize {
        self.videos.len()
    }
    fn name(&self, i: usize) -> &str {
        self.videos.get(i).map_or("", |e| e.name.as_str())
    }
    fn video(&self, i: usize) -> Result<Video> {
        let e = self.videos.get(i).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: video {i} requested, the dataset has {}",
                self.path.display(),
                self.videos.len()
            ))
        })?;
        let file = &self.files[e.file];
        let short = e.name.rsplit('/').next().unwrap_or(&e.name);
        let mut v = load_video(file, short, &e.record)?;
        v.name = e.name.clone();
        Ok(v)
    }
}
