//! The synthetic dynamic-scene generator (format `pointst3r-synth`, see docs/formats.md).
//!
//! Each video is a scene of analytic, textured primitives rendered by per-pixel ray casting:
//!
//! * a closed room (floor, ceiling, four walls) with background billboards at several depths
//!   and static boxes/spheres on the floor;
//! * K moving objects (ellipsoids, boxes, two-sided cards) with smooth random translation
//!   (drift plus oscillation, so they leave the frame and come back), spin plus wobble and
//!   uniform scale change; they occlude each other and the background;
//! * a pinhole camera with a random field of view that translates and rotates smoothly (or
//!   stays still, for a share of the videos);
//! * procedural textures (value/gradient fBm noise, stripes, checkers, blobs, gradients,
//!   noise-masked mixtures) or crops of photographs from a textures folder, mip-mapped and
//!   sampled trilinearly in UV space so they move with the surfaces;
//! * Lambertian shading under a slowly turning directional light, brightness drift, a colour
//!   tint and Gaussian sensor noise.
//!
//! Tracks start at a random frame on a random visible surface point (about half on moving
//! objects) and are followed exactly; occlusion is the exact ray-cast test of docs/formats.md.
//!
//! Everything is deterministic by seed: each video and each frame draws from its own stream
//! derived from (seed, video index, frame), so the output does not depend on thread count.

use std::io::Write as _;

use image::ImageEncoder as _;
use std::path::{Path, PathBuf};

use ndarray::{Array2, Array3, Array4};
use rayon::prelude::*;

use crate::error::{Error, Result};

pub mod math;
pub mod render;
pub mod rng;
pub mod scene;
pub mod texture;
pub mod tracks;

#[cfg(test)]
mod tests;

/// Relative tolerance of the occlusion test (docs/formats.md), also in `dataset.json`.
pub const OCCLUSION_RELATIVE: f64 = 1e-4;
/// Absolute tolerance of the occlusion test in metres (docs/formats.md).
pub const OCCLUSION_ABSOLUTE: f64 = 1e-4;

/// Relative tolerance of the dense-correspondence z-buffer test (docs/formats.md).
pub const CORRESPONDENCE_RELATIVE: f64 = 0.03;
/// Absolute tolerance of the dense-correspondence z-buffer test in metres (docs/formats.md).
pub const CORRESPONDENCE_ABSOLUTE: f64 = 0.01;

/// The format name written to `dataset.json`.
pub const FORMAT: &str = "pointst3r-synth";
/// The format version written to `dataset.json`.
pub const VERSION: u64 = 1;

/// What to generate.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthConfig {
    /// Number of videos.
    pub videos: usize,
    /// Frames per video (at least 2).
    pub frames: usize,
    /// Frame width in pixels (at least 16).
    pub width: usize,
    /// Frame height in pixels (at least 16).
    pub height: usize,
    /// Tracks per video (at least 1).
    pub tracks: usize,
    /// Moving objects per video, drawn uniformly in `[min, max]` (max at most 64).
    pub objects: (usize, usize),
    /// Seed: the dataset is a function of the config, seed included.
    pub seed: u64,
    /// Share of videos whose camera does not move, in [0, 1].
    pub static_camera_share: f64,
    /// Share of tracks put on moving objects (where objects are visible), in [0, 1].
    pub dynamic_share: f64,
    /// A folder of JPEG/PNG photographs; crops of them texture surfaces (`photo_share` of
    /// them), the rest are procedural.
    pub textures: Option<PathBuf>,
    /// Share of surfaces textured with photographs when `textures` is given, in [0, 1].
    pub photo_share: f64,
    /// Colour supersampling: `n x n` rays per pixel (1 = none; at most 4).
    pub supersample: usize,
    /// Preset name recorded in `dataset.json` (`val`, `train`), `None` for custom.
    pub preset: Option<String>,
}

impl Default for SynthConfig {
    /// The `val` preset.
    fn default() -> Self {
        SynthConfig {
            videos: 30,
            frames: 48,
            width: 512,
            height: 384,
            tracks: 256,
            objects: (3, 7),
            seed: 20_260_001,
            static_camera_share: 0.25,
            dynamic_share: 0.5,
            textures: None,
            photo_share: 0.5,
            supersample: 2,
            preset: Some("val".into()),
        }
    }
}

impl SynthConfig {
    /// A named preset:
    /// * `val` — the fixed benchmark: 30 videos x 48 frames at 512x384, 256 tracks per video,
    ///   3–7 moving objects, 2x2 supersampling, seed 20260001;
    /// * `train` — training data: 2000 videos x 24 frames at 256x192, 256 tracks, 2–8
    ///   objects, no supersampling, another seed (disjoint from `val`).
    ///
    /// Fields can be changed afterwards (frames, resolution, ...).
    pub fn preset(name: &str) -> Result<SynthConfig> {
        match name {
            "val" => Ok(SynthConfig::default()),
            "train" => Ok(SynthConfig {
                videos: 2000,
                frames: 24,
                width: 256,
                height: 192,
                tracks: 256,
                objects: (2, 8),
                seed: 7_100_003,
                static_camera_share: 0.2,
                dynamic_share: 0.5,
                textures: None,
                photo_share: 0.5,
                supersample: 1,
                preset: Some("train".into()),
            }),
            other => Err(Error::Invalid(format!(
                "unknown synth preset `{other}` (known: val, train)"
            ))),
        }
    }

    /// Checks every field; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let bad =
            |field: &str, msg: String| Err(Error::Invalid(format!("synth config: {field}: {msg}")));
        if self.videos == 0 {
            return bad("videos", "must be at least 1".into());
        }
        if self.frames < 2 {
            return bad("frames", format!("{}, must be at least 2", self.frames));
        }
        if self.width < 16 || self.height < 16 {
            return bad(
                "width/height",
                format!("{}x{}, must be at least 16x16", self.width, self.height),
            );
        }
        if self.width > 8192 || self.height > 8192 {
            return bad(
                "width/height",
                format!("{}x{}, must be at most 8192x8192", self.width, self.height),
            );
        }
        let px = self.width as u128 * self.height as u128 * self.frames as u128;
        if px > 1 << 30 {
            return bad(
                "frames/width/height",
                format!(
                    "{} frames of {}x{} is more than 2^30 pixels per video (memory)",
                    self.frames, self.width, self.height
                ),
            );
        }
        if self.tracks > 1 << 20 {
            return bad("tracks", format!("{}, at most 2^20 per video", self.tracks));
        }
        if self.tracks == 0 {
            return bad("tracks", "must be at least 1".into());
        }
        let (a, b) = self.objects;
        if a > b || b > 64 {
            return bad("objects", format!("({a}, {b}): need min <= max <= 64"));
        }
        for (name, v) in [
            ("static_camera_share", self.static_camera_share),
            ("dynamic_share", self.dynamic_share),
            ("photo_share", self.photo_share),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return bad(name, format!("{v}, must be in [0, 1]"));
            }
        }
        if !(1..=4).contains(&self.supersample) {
            return bad(
                "supersample",
                format!("{}, must be 1..=4", self.supersample),
            );
        }
        if let Some(dir) = &self.textures {
            if !dir.is_dir() {
                return Err(Error::Invalid(format!(
                    "synth config: textures: {} is not a folder",
                    dir.display()
                )));
            }
        }
        Ok(())
    }

    /// The preset name to record: `preset` if the config is that preset with at most
    /// `videos` changed (a prefix or extension of the same video sequence), else `None`.
    pub fn effective_preset(&self) -> Option<String> {
        let name = self.preset.as_deref()?;
        let base = SynthConfig::preset(name).ok()?;
        (SynthConfig {
            videos: base.videos,
            ..self.clone()
        } == base)
            .then(|| name.to_string())
    }

    /// Name of video `index`.
    pub fn video_name(index: usize) -> String {
        format!("synth_{index:04}")
    }
}

/// One rendered video held in memory: frames and every annotation of `annotations.npz`.
#[derive(Clone, Debug)]
pub struct SynthVideo {
    pub name: String,
    /// `T` RGB8 frames, `width x height`.
    pub frames: Vec<image::RgbImage>,
    /// `[N, T, 2]` pixels, raster convention.
    pub tracks_2d: Array3<f32>,
    /// `[N, T, 3]` world coordinates.
    pub tracks_3d: Array3<f32>,
    /// `[N, T]` occluded or out of frame.
    pub occluded: Array2<bool>,
    /// `[N, T]` outside the image or behind the camera.
    pub out_of_frame: Array2<bool>,
    /// `[N]` on a moving object.
    pub dynamic: Vec<bool>,
    /// `[N]` 0 static, k object k.
    pub track_object: Vec<i32>,
    /// `[N]` the frame each track was sampled at (visible there).
    pub query_frame: Vec<i32>,
    /// `[T]` fx, fy, cx, cy.
    pub intrinsics: Vec<[f32; 4]>,
    /// `[T]` world-to-camera 4x4.
    pub extrinsics_w2c: Vec<[[f32; 4]; 4]>,
    /// `[T, H, W]` camera-space depth at pixel centres, `inf` where nothing is hit.
    pub depth: Array3<f32>,
    /// `[T, H, W]` 0 static, k object k, 255 nothing.
    pub object_id: Array3<u8>,
    /// `[T, K+1, 4, 4]` object-to-world.
    pub object_poses: Array4<f32>,
}

impl SynthVideo {
    /// Number of tracks.
    pub fn num_tracks(&self) -> usize {
        self.tracks_2d.shape()[0]
    }
    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.frames.len()
    }
    /// Number of moving objects K.
    pub fn num_objects(&self) -> usize {
        self.object_poses.shape()[1] - 1
    }
}

fn photos(cfg: &SynthConfig) -> Result<Vec<PathBuf>> {
    match &cfg.textures {
        Some(dir) => texture::list_images(dir),
        None => Ok(Vec::new()),
    }
}

/// Renders video `index` of the dataset `cfg` describes, in memory (no files written).
pub fn render_video(cfg: &SynthConfig, index: usize) -> Result<SynthVideo> {
    cfg.validate()?;
    render_with(cfg, index, &photos(cfg)?)
}

fn render_with(cfg: &SynthConfig, index: usize, photos: &[PathBuf]) -> Result<SynthVideo> {
    let sc = scene::build(cfg, index, photos)?;
    render_scene(&sc, cfg, index)
}

/// Renders a given scene (also used by tests on constructed scenes).
pub fn render_scene(sc: &scene::Scene, cfg: &SynthConfig, index: usize) -> Result<SynthVideo> {
    let (w, h, nt) = (sc.width, sc.height, sc.frames);
    let seed = rng::hash(&[cfg.seed, index as u64, 0xF4A3E5]);
    let states: Vec<render::FrameState> = (0..nt).map(|t| render::frame_state(sc, t)).collect();
    let bufs: Vec<render::FrameBuffers> = states
        .par_iter()
        .enumerate()
        .map(|(t, fs)| render::render_frame(sc, fs, t, cfg.supersample, seed))
        .collect();
    let tr = tracks::sample(sc, &states, cfg.tracks, cfg.dynamic_share, seed);
    let n = tr.n;
    let k = sc.num_objects();
    let mut frames = Vec::with_capacity(nt);
    let mut depth = Vec::with_capacity(nt * w * h);
    let mut ids = Vec::with_capacity(nt * w * h);
    for b in bufs {
        frames.push(
            image::RgbImage::from_raw(w as u32, h as u32, b.rgb)
                .ok_or_else(|| Error::Invalid("internal: frame buffer size".into()))?,
        );
        depth.extend_from_slice(&b.depth);
        ids.extend_from_slice(&b.ids);
    }
    let mut poses = Vec::with_capacity(nt * (k + 1) * 16);
    for fs in &states {
        for p in &fs.poses {
            poses.extend(p.affine().to_4x4().iter().flatten());
        }
    }
    let shape_err = |e: ndarray::ShapeError| Error::Invalid(format!("internal: {e}"));
    Ok(SynthVideo {
        name: SynthConfig::video_name(index),
        frames,
        tracks_2d: Array3::from_shape_vec((n, nt, 2), tr.tracks_2d).map_err(shape_err)?,
        tracks_3d: Array3::from_shape_vec((n, nt, 3), tr.tracks_3d).map_err(shape_err)?,
        occluded: Array2::from_shape_vec((n, nt), tr.occluded).map_err(shape_err)?,
        out_of_frame: Array2::from_shape_vec((n, nt), tr.out_of_frame).map_err(shape_err)?,
        dynamic: tr.track_object.iter().map(|&o| o > 0).collect(),
        track_object: tr.track_object,
        query_frame: tr.query_frame.iter().map(|&t| t as i32).collect(),
        intrinsics: vec![sc.k.map(|x| x as f32); nt],
        extrinsics_w2c: states.iter().map(|fs| fs.w2c.to_4x4()).collect(),
        depth: Array3::from_shape_vec((nt, h, w), depth).map_err(shape_err)?,
        object_id: Array3::from_shape_vec((nt, h, w), ids).map_err(shape_err)?,
        object_poses: Array4::from_shape_vec((nt, k + 1, 4, 4), poses).map_err(shape_err)?,
    })
}

/// Writes one video's `frames/*.png` and `annotations.npz` under `dir` (created).
pub fn write_video(v: &SynthVideo, dir: &Path) -> Result<()> {
    let fdir = dir.join("frames");
    std::fs::create_dir_all(&fdir).map_err(|e| Error::io(&fdir, e))?;
    for (t, img) in v.frames.iter().enumerate() {
        let p = fdir.join(format!("{t:05}.png"));
        let mut buf = Vec::new();
        image::codecs::png::PngEncoder::new_with_quality(
            &mut buf,
            image::codecs::png::CompressionType::Fast,
            image::codecs::png::FilterType::Adaptive,
        )
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| Error::format(&p, format!("PNG encoding failed: {e}")))?;
        std::fs::write(&p, &buf).map_err(|e| Error::io(&p, e))?;
    }
    let (n, nt) = (v.num_tracks(), v.num_frames());
    let (h, w) = (v.depth.shape()[1], v.depth.shape()[2]);
    let k = v.num_objects();
    let path = dir.join("annotations.npz");
    let mut z = crate::io::npz::NpzWriter::create(&path)?;
    z.add("tracks_2d", &[n, nt, 2], &flat(&v.tracks_2d))?;
    z.add("tracks_3d", &[n, nt, 3], &flat(&v.tracks_3d))?;
    z.add("occluded", &[n, nt], &flat(&v.occluded))?;
    z.add("out_of_frame", &[n, nt], &flat(&v.out_of_frame))?;
    z.add("dynamic", &[n], &v.dynamic)?;
    z.add("track_object", &[n], &v.track_object)?;
    z.add("query_frame", &[n], &v.query_frame)?;
    let intr: Vec<f32> = v.intrinsics.iter().flatten().copied().collect();
    z.add("intrinsics", &[nt, 4], &intr)?;
    let extr: Vec<f32> = v
        .extrinsics_w2c
        .iter()
        .flatten()
        .flatten()
        .copied()
        .collect();
    z.add("extrinsics_w2c", &[nt, 4, 4], &extr)?;
    let d16: Vec<half::f16> = v.depth.iter().map(|&d| half::f16::from_f32(d)).collect();
    z.add("depth", &[nt, h, w], &d16)?;
    z.add("object_id", &[nt, h, w], &flat(&v.object_id))?;
    z.add("object_poses", &[nt, k + 1, 4, 4], &flat(&v.object_poses))?;
    z.finish()
}

fn flat<T: Clone, D: ndarray::Dimension>(a: &ndarray::Array<T, D>) -> Vec<T> {
    a.iter().cloned().collect()
}

/// Generates the dataset `cfg` describes into folder `out` (created; an existing non-empty
/// folder is refused, nothing is ever overwritten). Videos are rendered in parallel, one per
/// rayon task; `on_video_done` is called with each finished video's name. `dataset.json` is
/// written last, so a folder without it is an interrupted run.
pub fn generate(
    cfg: &SynthConfig,
    out: &Path,
    on_video_done: &(dyn Fn(&str) + Sync),
) -> Result<()> {
    cfg.validate()?;
    let photos = photos(cfg)?;
    if out.exists() {
        if !out.is_dir() {
            return Err(Error::Invalid(format!(
                "{}: exists and is not a folder; refusing to overwrite it",
                out.display()
            )));
        }
        let entries: Vec<std::path::PathBuf> = std::fs::read_dir(out)
            .map_err(|e| Error::io(out, e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        if !entries.is_empty() {
            let videos = entries
                .iter()
                .filter(|p| {
                    p.is_dir()
                        && p.file_name()
                            .is_some_and(|n| n.to_string_lossy().starts_with("synth_"))
                })
                .count();
            if videos > 0 && !out.join("dataset.json").exists() {
                return Err(Error::Invalid(format!(
                    "{}: holds {videos} video folders but no dataset.json: an interrupted synth \
                     run (dataset.json is written last); remove the folder and run again",
                    out.display()
                )));
            }
            return Err(Error::Invalid(format!(
                "{}: folder exists and is not empty; refusing to write into it (choose a new \
                 or empty folder)",
                out.display()
            )));
        }
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    (0..cfg.videos).into_par_iter().try_for_each(|i| {
        let v = render_with(cfg, i, &photos)?;
        write_video(&v, &out.join(&v.name))?;
        on_video_done(&v.name);
        Ok::<(), Error>(())
    })?;
    let names: Vec<String> = (0..cfg.videos).map(SynthConfig::video_name).collect();
    let meta = serde_json::json!({
        "format": FORMAT,
        "version": VERSION,
        "videos": names,
        "width": cfg.width,
        "height": cfg.height,
        "frames": cfg.frames,
        "tracks": cfg.tracks,
        "seed": cfg.seed,
        "preset": cfg.effective_preset(),
        "occlusion_tolerance": {"relative": OCCLUSION_RELATIVE, "absolute": OCCLUSION_ABSOLUTE},
        "correspondence_tolerance": {
            "relative": CORRESPONDENCE_RELATIVE,
            "absolute": CORRESPONDENCE_ABSOLUTE,
        },
        "generator": format!("pointst3r {}", env!("CARGO_PKG_VERSION")),
    });
    let path = out.join("dataset.json");
    let tmp = out.join("dataset.json.partial");
    let text = serde_json::to_string_pretty(&meta)
        .map_err(|e| Error::Invalid(format!("internal: {e}")))?;
    let mut f = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
    f.write_all(text.as_bytes())
        .and_then(|_| f.write_all(b"\n"))
        .and_then(|_| f.sync_all())
        .map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))
}
