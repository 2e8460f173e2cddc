//! Reader for our synthetic benchmark format `pointst3r-synth` (written by `pointst3r synth`;
//! see docs/formats.md): `<root>/dataset.json`, `<root>/<video>/frames/%05d.png`,
//! `<root>/<video>/annotations.npz`.
//!
//! Videos carry frames as [`Frames::Files`], tracks, occlusion, world-frame 3D tracks,
//! per-frame intrinsics and world-to-camera extrinsics and the dynamic labels; `valid` is
//! `None` (every annotation is exact). The path may be the root folder or its `dataset.json`.

use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3, ArrayD, Ix2, Ix3};

use super::{Dataset, Format, Frames, PointsFrame, Video};
use crate::error::{Error, Result};
use crate::io::npz::NpzReader;

/// The format name in `dataset.json`.
const FORMAT_NAME: &str = "pointst3r-synth";
/// The format version this reader understands.
const SUPPORTED_VERSION: u64 = 1;

fn root_of(path: &Path) -> PathBuf {
    if path.file_name().is_some_and(|n| n == "dataset.json") && path.is_file() {
        path.parent().map(Path::to_path_buf).unwrap_or_default()
    } else {
        path.to_path_buf()
    }
}

/// Whether `path` (a folder, or its `dataset.json`) holds a `dataset.json` whose `format` is
/// `pointst3r-synth`.
pub fn looks_like(path: &Path) -> bool {
    let file = root_of(path).join("dataset.json");
    let Ok(text) = std::fs::read_to_string(&file) else {
        return false;
    };
    serde_json::from_str::<serde_json::Value>(&text)
        .ok()
        .and_then(|v| {
            v.get("format")
                .and_then(|f| f.as_str())
                .map(|f| f == FORMAT_NAME)
        })
        .unwrap_or(false)
}

/// An opened synthetic dataset.
struct SynthDataset {
    root: PathBuf,
    videos: Vec<String>,
    width: u32,
    height: u32,
    frames: usize,
}

/// Opens the dataset at `path` (the root folder or its `dataset.json`), validating
/// `dataset.json` and that every listed video has its annotations.
pub fn open(path: &Path) -> Result<Box<dyn Dataset>> {
    let root = root_of(path);
    let file = root.join("dataset.json");
    let text = std::fs::read_to_string(&file).map_err(|e| Error::io(&file, e))?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| Error::format(&file, format!("not valid JSON: {e}")))?;
    let obj = v
        .as_object()
        .ok_or_else(|| Error::format(&file, "expected a JSON object"))?;
    let get = |field: &str| {
        obj.get(field)
            .ok_or_else(|| Error::field(&file, field, "missing"))
    };
    let format = get("format")?
        .as_str()
        .ok_or_else(|| Error::field(&file, "format", "expected a string"))?;
    if format != FORMAT_NAME {
        return Err(Error::field(
            &file,
            "format",
            format!("`{format}`, expected `{FORMAT_NAME}`"),
        ));
    }
    let version = get("version")?
        .as_u64()
        .ok_or_else(|| Error::field(&file, "version", "expected a non-negative integer"))?;
    if version != SUPPORTED_VERSION {
        return Err(Error::field(
            &file,
            "version",
            format!("{version}, this reader supports version {SUPPORTED_VERSION}"),
        ));
    }
    let uint = |field: &str| -> Result<u64> {
        get(field)?
            .as_u64()
            .ok_or_else(|| Error::field(&file, field, "expected a non-negative integer"))
    };
    let (width, height, frames) = (uint("width")?, uint("height")?, uint("frames")?);
    if width == 0 || height == 0 || width > u32::MAX as u64 || height > u32::MAX as u64 {
        return Err(Error::field(
            &file,
            "width/height",
            format!("{width}x{height} is not a valid frame size"),
        ));
    }
    if frames == 0 {
        return Err(Error::field(&file, "frames", "must be at least 1"));
    }
    let list = get("videos")?
        .as_array()
        .ok_or_else(|| Error::field(&file, "videos", "expected a list of names"))?;
    let mut videos = Vec::with_capacity(list.len());
    for (i, n) in list.iter().enumerate() {
        let name = n
            .as_str()
            .ok_or_else(|| Error::field(&file, format!("videos[{i}]"), "expected a string"))?;
        if name.is_empty() || name.contains(['/', '\\']) || name == "." || name == ".." {
            return Err(Error::field(
                &file,
                format!("videos[{i}]"),
                format!("`{name}` is not a folder name"),
            ));
        }
        let anno = root.join(name).join("annotations.npz");
        if !anno.is_file() {
            return Err(Error::field(
                &file,
                format!("videos[{i}]"),
                format!("video `{name}` is listed but {} is missing", anno.display()),
            ));
        }
        videos.push(name.to_string());
    }
    Ok(Box::new(SynthDataset {
        root,
        videos,
        width: width as u32,
        height: height as u32,
        frames: frames as usize,
    }))
}

fn shape_is(path: &Path, key: &str, got: &[usize], want: &[usize]) -> Result<()> {
    if got != want {
        return Err(Error::field(
            path,
            key,
            format!("shape {got:?}, expected {want:?}"),
        ));
    }
    Ok(())
}

fn fixed<D: ndarray::Dimension, T>(
    path: &Path,
    key: &str,
    a: ArrayD<T>,
) -> Result<ndarray::Array<T, D>> {
    a.into_dimensionality::<D>()
        .map_err(|e| Error::field(path, key, e.to_string()))
}

impl Dataset for SynthDataset {
    fn format(&self) -> Format {
        Format::Synth
    }

    fn path(&self) -> &Path {
        &self.root
    }

    fn len(&self) -> usize {
        self.videos.len()
    }

    fn name(&self, i: usize) -> &str {
        &self.videos[i]
    }

    fn video(&self, i: usize) -> Result<Video> {
        let name = self.videos.get(i).ok_or_else(|| {
            Error::Invalid(format!(
                "{}: video {i} requested, the dataset has {}",
                self.root.display(),
                self.videos.len()
            ))
        })?;
        let dir = self.root.join(name);
        let anno = dir.join("annotations.npz");
        let mut z = NpzReader::open(&anno)?;
        let t = self.frames;
        let tracks = z.read_f32("tracks_2d", 3)?;
        let n = tracks.shape()[0];
        shape_is(&anno, "tracks_2d", tracks.shape(), &[n, t, 2])?;
        let tracks: Array3<f32> = fixed::<Ix3, _>(&anno, "tracks_2d", tracks)?;
        let p3 = z.read_f32("tracks_3d", 3)?;
        shape_is(&anno, "tracks_3d", p3.shape(), &[n, t, 3])?;
        let p3: Array3<f32> = fixed::<Ix3, _>(&anno, "tracks_3d", p3)?;
        let occ = z.read_bool("occluded", 2)?;
        shape_is(&anno, "occluded", occ.shape(), &[n, t])?;
        let occluded: Array2<bool> = fixed::<Ix2, _>(&anno, "occluded", occ)?;
        let dynamic = z.read_bool("dynamic", 1)?;
        shape_is(&anno, "dynamic", dynamic.shape(), &[n])?;
        let k = z.read_f32("intrinsics", 2)?;
        shape_is(&anno, "intrinsics", k.shape(), &[t, 4])?;
        let e = z.read_f32("extrinsics_w2c", 3)?;
        shape_is(&anno, "extrinsics_w2c", e.shape(), &[t, 4, 4])?;
        let intrinsics = k.outer_iter().map(|r| [r[0], r[1], r[2], r[3]]).collect();
        let extrinsics_w2c = e
            .outer_iter()
            .map(|m| {
                let mut a = [[0.0f32; 4]; 4];
                for (r, row) in a.iter_mut().enumerate() {
                    for (c, x) in row.iter_mut().enumerate() {
                        *x = m[[r, c]];
                    }
                }
                a
            })
            .collect();
        let fdir = dir.join("frames");
        let paths: Vec<PathBuf> = (0..t).map(|j| fdir.join(format!("{j:05}.png"))).collect();
        if let Some(missing) = paths.iter().find(|p| !p.is_file()) {
            return Err(Error::format(
                missing,
                format!("frame missing ({name} has {t} frames per dataset.json)"),
            ));
        }
        let v = Video {
            name: name.clone(),
            frames: Frames::Files {
                paths,
                width: self.width,
                height: self.height,
            },
            tracks,
            occluded,
            valid: None,
            tracks_3d: Some(p3),
            points_3d_frame: Some(PointsFrame::World),
            intrinsics: Some(intrinsics),
            extrinsics_w2c: Some(extrinsics_w2c),
            dynamic: Some(dynamic.iter().copied().collect()),
            queries_txy: None,
        };
        v.validate(&anno)?;
        Ok(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{generate, render_video, SynthConfig};

    fn cfg() -> SynthConfig {
        SynthConfig {
            videos: 2,
            frames: 4,
            width: 40,
            height: 32,
            tracks: 12,
            objects: (1, 3),
            seed: 5,
            preset: None,
            supersample: 1,
            ..SynthConfig::default()
        }
    }

    #[test]
    fn synth_reader_round_trip() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("ds");
        let done = std::sync::Mutex::new(Vec::new());
        generate(&cfg(), &root, &|n| done.lock().unwrap().push(n.to_string())).unwrap();
        let mut done = done.into_inner().unwrap();
        done.sort();
        assert_eq!(done, vec!["synth_0000", "synth_0001"]);
        assert!(looks_like(&root));
        assert!(looks_like(&root.join("dataset.json")));
        assert!(!looks_like(d.path()));
        let ds = open(&root).unwrap();
        assert_eq!(ds.len(), 2);
        assert_eq!(ds.format(), Format::Synth);
        assert_eq!(ds.name(1), "synth_0001");
        let v = ds.video(1).unwrap();
        let mem = render_video(&cfg(), 1).unwrap();
        assert_eq!(v.tracks, mem.tracks_2d);
        assert_eq!(v.occluded, mem.occluded);
        assert_eq!(v.tracks_3d.as_ref().unwrap(), &mem.tracks_3d);
        assert_eq!(v.dynamic.as_ref().unwrap(), &mem.dynamic);
        assert_eq!(v.extrinsics_w2c.as_ref().unwrap(), &mem.extrinsics_w2c);
        assert_eq!(v.intrinsics.as_ref().unwrap(), &mem.intrinsics);
        assert!(v.valid.is_none());
        assert_eq!(v.points_3d_frame, Some(PointsFrame::World));
        let img = v.frames.get(2, ds.path()).unwrap();
        assert_eq!(img, mem.frames[2]);
        // the other arrays of annotations.npz are there with the documented shapes
        let mut z = NpzReader::open(root.join("synth_0001/annotations.npz")).unwrap();
        let depth = z.read("depth").unwrap();
        assert_eq!(depth.shape, vec![4, 32, 40]);
        assert_eq!(depth.dtype.descr(), "<f2");
        assert_eq!(z.read("object_id").unwrap().shape, vec![4, 32, 40]);
        let k = mem.num_objects();
        assert_eq!(z.read("object_poses").unwrap().shape, vec![4, k + 1, 4, 4]);
        assert_eq!(z.read("track_object").unwrap().shape, vec![12]);
        assert_eq!(z.read("out_of_frame").unwrap().shape, vec![12, 4]);
        assert!(ds.video(2).is_err());
    }

    #[test]
    fn synth_reader_errors_name_file_and_field() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path().join("ds");
        generate(&cfg(), &root, &|_| {}).unwrap();
        let file = root.join("dataset.json");
        let orig: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
        let check = |edit: &dyn Fn(&mut serde_json::Value), want: &str| {
            let mut v = orig.clone();
            edit(&mut v);
            std::fs::write(&file, v.to_string()).unwrap();
            let e = open(&root).err().expect("should fail").to_string();
            assert!(e.contains("dataset.json") && e.contains(want), "{e}");
        };
        check(&|v| v["version"] = 2.into(), "version");
        check(&|v| v["format"] = "other".into(), "format");
        check(
            &|v| {
                v.as_object_mut().unwrap().remove("frames");
            },
            "`frames`",
        );
        check(
            &|v| {
                v.as_object_mut().unwrap().remove("videos");
            },
            "`videos`",
        );
        check(
            &|v| {
                v["videos"]
                    .as_array_mut()
                    .unwrap()
                    .push("synth_0009".into())
            },
            "synth_0009",
        );
        check(&|v| v["width"] = "wide".into(), "width");
        std::fs::write(&file, "{not json").unwrap();
        assert!(open(&root).err().unwrap().to_string().contains("JSON"));
        // restore, then remove a frame: the video fails naming the frame
        std::fs::write(&file, orig.to_string()).unwrap();
        std::fs::remove_file(root.join("synth_0000/frames/00003.png")).unwrap();
        let ds = open(&root).unwrap();
        let e = ds.video(0).unwrap_err().to_string();
        assert!(e.contains("00003.png"), "{e}");
        assert!(ds.video(1).is_ok());
    }
}
