//! Frames for `track`: a folder of JPEG/PNG images (in file-name order), or a video decoded by
//! an installed `ffmpeg` (raw RGB piped out of the process; no video codec lives in this crate).

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Command, Stdio};

use image::RgbImage;

use crate::error::{Error, Result};

/// Where frames come from.
pub enum FrameSource {
    /// Image files, sorted by name.
    Files(Vec<PathBuf>, (u32, u32)),
    /// A video file, decoded by `ffmpeg`.
    Video {
        path: PathBuf,
        size: (u32, u32),
        frames: Option<usize>,
    },
}

fn is_image(p: &Path) -> bool {
    p.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
}

fn read_image(p: &Path) -> Result<RgbImage> {
    crate::io::imageio::read_rgb(p)
}

fn ffmpeg_missing(tool: &str, path: &Path, e: std::io::Error) -> Error {
    Error::format(
        path,
        format!(
            "decoding a video needs `{tool}` on the PATH ({e}); install ffmpeg \
             (e.g. `apt install ffmpeg`) or give a folder of JPEG/PNG frames"
        ),
    )
}

impl FrameSource {
    /// Opens a folder of images or a video file.
    pub fn open(path: &Path) -> Result<Self> {
        if path.is_dir() {
            let mut files: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(|e| Error::io(path, e))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file() && is_image(p))
                .collect();
            files.sort();
            let first = files.first().ok_or_else(|| {
                Error::format(path, "the folder holds no .png / .jpg / .jpeg frames")
            })?;
            let size = read_image(first)?.dimensions();
            return Ok(FrameSource::Files(files, size));
        }
        if !path.is_file() {
            return Err(Error::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or folder"),
            ));
        }
        let out = Command::new("ffprobe")
            .args([
                "-v",
                "error",
                "-select_streams",
                "v:0",
                "-show_entries",
                "stream=width,height,nb_frames",
                "-of",
                "csv=p=0",
            ])
            .arg(path)
            .output()
            .map_err(|e| ffmpeg_missing("ffprobe", path, e))?;
        if !out.status.success() {
            return Err(Error::format(
                path,
                format!(
                    "ffprobe cannot read it as a video: {}",
                    String::from_utf8_lossy(&out.stderr).trim()
                ),
            ));
        }
        let text = String::from_utf8_lossy(&out.stdout);
        let fields: Vec<&str> = text.trim().split(',').map(str::trim).collect();
        let num = |i: usize| fields.get(i).and_then(|v| v.parse::<u64>().ok());
        let (w, h) = match (num(0), num(1)) {
            (Some(w), Some(h)) if w > 0 && h > 0 && w < 1 << 16 && h < 1 << 16 => {
                (w as u32, h as u32)
            }
            _ => {
                return Err(Error::format(
                    path,
                    format!(
                        "ffprobe found no video stream size (said {:?})",
                        text.trim()
                    ),
                ))
            }
        };
        Ok(FrameSource::Video {
            path: path.to_path_buf(),
            size: (w, h),
            frames: num(2).map(|n| n as usize),
        })
    }

    /// Frame size (width, height).
    pub fn size(&self) -> (u32, u32) {
        match self {
            FrameSource::Files(_, s) => *s,
            FrameSource::Video { size, .. } => *size,
        }
    }

    /// Number of frames, when known up front.
    pub fn len_hint(&self) -> Option<usize> {
        match self {
            FrameSource::Files(f, _) => Some(f.len()),
            FrameSource::Video { frames, .. } => *frames,
        }
    }

    /// The frames, in order.
    pub fn frames(&self) -> Result<Frames<'_>> {
        Ok(match self {
            FrameSource::Files(files, size) => Frames::Files {
                files: files.iter(),
                size: *size,
            },
            FrameSource::Video { path, size, .. } => {
                let mut child = Command::new("ffmpeg")
                    .args(["-v", "error", "-nostdin", "-i"])
                    .arg(path)
                    .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
                    .stdin(Stdio::null())
                    .stdout(Stdio::piped())
                    .stderr(Stdio::piped())
                    .spawn()
                    .map_err(|e| ffmpeg_missing("ffmpeg", path, e))?;
                let stdout = child.stdout.take().expect("piped");
                Frames::Video {
                    child,
                    stdout,
                    path,
                    size: *size,
                    done: false,
                }
            }
        })
    }
}

/// Iterator over a [`FrameSource`]'s frames.
pub enum Frames<'a> {
    Files {
        files: std::slice::Iter<'a, PathBuf>,
        size: (u32, u32),
    },
    Video {
        child: Child,
        stdout: ChildStdout,
        path: &'a Path,
        size: (u32, u32),
        done: bool,
    },
}

impl Iterator for Frames<'_> {
    type Item = Result<RgbImage>;

    fn next(&mut self) -> Option<Self::Item> {
        match self {
            Frames::Files { files, size } => {
                let p = files.next()?;
                Some(read_image(p).and_then(|img| {
                    if img.dimensions() == *size {
                        Ok(img)
                    } else {
                        Err(Error::format(
                            p,
                            format!(
                                "frame is {}x{}, the first frame is {}x{}",
                                img.width(),
                                img.height(),
                                size.0,
                                size.1
                            ),
                        ))
                    }
                }))
            }
            Frames::Video {
                child,
                stdout,
                path,
                size,
                done,
            } => {
                if *done {
                    return None;
                }
                let n = size.0 as usize * size.1 as usize * 3;
                let mut buf = vec![0u8; n];
                let mut got = 0;
                while got < n {
                    match stdout.read(&mut buf[got..]) {
                        Ok(0) => break,
                        Ok(k) => got += k,
                        Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                        Err(e) => {
                            *done = true;
                            return Some(Err(Error::io(path, e)));
                        }
                    }
                }
                if got == n {
                    return Some(Ok(
                        RgbImage::from_raw(size.0, size.1, buf).expect("buffer sized for frame")
                    ));
                }
                *done = true;
                let mut err = String::new();
                if let Some(mut e) = child.stderr.take() {
                    let _ = e.read_to_string(&mut err);
                }
                let status = child.wait();
                match status {
                    Ok(s) if s.success() && got == 0 => None,
                    Ok(s) if s.success() => Some(Err(Error::format(
                        path,
                        format!("ffmpeg ended mid-frame ({got} of {n} bytes)"),
                    ))),
                    Ok(s) => Some(Err(Error::format(
                        path,
                        format!("ffmpeg failed ({s}): {}", err.trim()),
                    ))),
                    Err(e) => Some(Err(Error::io(path, e))),
                }
            }
        }
    }
}

impl Drop for Frames<'_> {
    fn drop(&mut self) {
        if let Frames::Video { child, done, .. } = self {
            if !*done {
                let _ = child.kill();
            }
            let _ = child.wait();
        }
    }
}
