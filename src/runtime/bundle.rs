//! Model bundles: a folder with `model.json` and the ONNX graphs (weights as external data).
//!
//! [`Bundle::open`] reads and validates `model.json` and, unless asked not to, checks every
//! listed file's size and SHA-256. Every error names the file and the field.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use sha2::Digest;

use crate::error::{Error, Result};

/// The bundle format this runtime reads.
pub const FORMAT: &str = "pointst3r-bundle";
/// The bundle format version this runtime reads.
pub const VERSION: u32 = 1;

/// One tensor of a graph's interface.
#[derive(Clone, Debug, Deserialize, PartialEq)]
pub struct TensorSpec {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: String,
}

/// One ONNX graph of a bundle.
#[derive(Clone, Debug, Deserialize)]
pub struct GraphSpec {
    pub file: String,
    #[serde(default)]
    pub data: Option<String>,
    #[serde(default)]
    pub purpose: String,
    pub inputs: Vec<TensorSpec>,
    pub outputs: Vec<TensorSpec>,
}

/// The network's input.
#[derive(Clone, Debug, Deserialize)]
pub struct InputSpec {
    pub width: u32,
    pub height: u32,
    pub channels: u32,
    pub layout: String,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

/// A listed file's size and checksum.
#[derive(Clone, Debug, Deserialize)]
pub struct FileSpec {
    pub sha256: String,
    pub bytes: u64,
}

/// `model.json`.
#[derive(Clone, Debug, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub name: String,
    pub architecture: String,
    pub input: InputSpec,
    pub patch: u32,
    pub desc_dim: usize,
    pub has_vis: bool,
    pub precision: String,
    pub graphs: BTreeMap<String, GraphSpec>,
    pub files: BTreeMap<String, FileSpec>,
}

/// An opened, validated bundle.
#[derive(Clone, Debug)]
pub struct Bundle {
    dir: PathBuf,
    manifest: Manifest,
}

/// The graphs every bundle has, and what the runtime needs of their interfaces.
pub const REQUIRED_GRAPHS: [&str; 2] = ["encoder", "decoder"];

impl Bundle {
    /// Opens the bundle in `dir`, validating `model.json` and checking every file's checksum.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        Self::open_with(dir, true)
    }

    /// As [`Bundle::open`]; `verify` false skips the checksums (sizes are still checked).
    pub fn open_with(dir: impl AsRef<Path>, verify: bool) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        if !dir.is_dir() {
            return Err(Error::format(
                &dir,
                "a model bundle must be a folder holding model.json",
            ));
        }
        let mpath = dir.join("model.json");
        let text = std::fs::read_to_string(&mpath).map_err(|e| Error::io(&mpath, e))?;
        let manifest: Manifest = serde_json::from_str(&text).map_err(|e| {
            // serde_json names the missing or mistyped member in its message.
            Error::format(&mpath, format!("invalid model.json: {e}"))
        })?;
        let b = Bundle { dir, manifest };
        b.validate(&mpath)?;
        b.check_files(verify)?;
        Ok(b)
    }

    fn validate(&self, mpath: &Path) -> Result<()> {
        let m = &self.manifest;
        let f = |field: &str, msg: String| Err(Error::field(mpath, field, msg));
        if m.format != FORMAT {
            return f("format", format!("`{}`, expected `{FORMAT}`", m.format));
        }
        if m.version != VERSION {
            return f(
                "version",
                format!("{}, this runtime reads version {VERSION}", m.version),
            );
        }
        let (w, h, p) = (m.input.width, m.input.height, m.patch);
        if p == 0 || w == 0 || h == 0 || w % p != 0 || h % p != 0 {
            return f(
                "input",
                format!("{w}x{h} is not a positive multiple of the patch size {p}"),
            );
        }
        if m.input.channels != 3 || m.input.layout != "NCHW" {
            return f(
                "input",
                format!(
                    "{} channels in {}, expected 3 in NCHW",
                    m.input.channels, m.input.layout
                ),
            );
        }
        if m.input.std.iter().any(|s| !(s.is_finite() && *s > 0.0))
            || m.input.mean.iter().any(|v| !v.is_finite())
        {
            return f(
                "input.std",
                "normalisation must be finite with std > 0".into(),
            );
        }
        if m.desc_dim == 0 {
            return f("desc_dim", "must be positive".into());
        }
        for g in REQUIRED_GRAPHS {
            let Some(spec) = m.graphs.get(g) else {
                return f("graphs", format!("no `{g}` graph"));
            };
            for file in std::iter::once(&spec.file).chain(spec.data.iter()) {
                if !m.files.contains_key(file) {
                    return f(
                        "files",
                        format!("`{file}` (graph `{g}`) has no checksum entry"),
                    );
                }
            }
        }
        let enc = &m.graphs["encoder"];
        let want = [1, 3, h as usize, w as usize];
        if enc.inputs.len() != 1 || enc.inputs[0].shape != want {
            return f(
                "graphs.encoder.inputs",
                format!(
                    "{:?}, expected one input of shape {want:?} for the bundle's {w}x{h} input",
                    enc.inputs.iter().map(|t| &t.shape).collect::<Vec<_>>()
                ),
            );
        }
        let dec = &m.graphs["decoder"];
        for name in ["desc1", "desc2"] {
            let Some(t) = dec.outputs.iter().find(|t| t.name == name) else {
                return f("graphs.decoder.outputs", format!("no `{name}` output"));
            };
            let nhwc = [1, h as usize, w as usize, m.desc_dim];
            let nchw = [1, m.desc_dim, h as usize, w as usize];
            if t.shape != nhwc && t.shape != nchw {
                return f(
                    "graphs.decoder.outputs",
                    format!(
                        "`{name}` has shape {:?}, expected {nhwc:?} or {nchw:?}",
                        t.shape
                    ),
                );
            }
        }
        Ok(())
    }

    fn check_files(&self, verify: bool) -> Result<()> {
        for (name, spec) in &self.manifest.files {
            if name.contains("..") || Path::new(name).is_absolute() {
                return Err(Error::field(
                    self.manifest_path(),
                    "files",
                    format!("`{name}` is not a plain file name"),
                ));
            }
            let path = self.dir.join(name);
            let meta = std::fs::metadata(&path).map_err(|e| Error::io(&path, e))?;
            if meta.len() != spec.bytes {
                return Err(Error::format(
                    &path,
                    format!(
                        "{} bytes, model.json says {} (truncated or replaced?)",
                        meta.len(),
                        spec.bytes
                    ),
                ));
            }
            if verify {
                let got = sha256_file(&path)?;
                if !got.eq_ignore_ascii_case(&spec.sha256) {
                    return Err(Error::format(
                        &path,
                        format!(
                            "SHA-256 {got}, model.json says {} (corrupt or replaced?)",
                            spec.sha256
                        ),
                    ));
                }
            }
        }
        Ok(())
    }

    /// The bundle's folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Path of `model.json`.
    pub fn manifest_path(&self) -> PathBuf {
        self.dir.join("model.json")
    }

    /// The parsed `model.json`.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Path of graph `name`'s `.onnx` file, if the bundle has that graph.
    pub fn graph_path(&self, name: &str) -> Option<PathBuf> {
        self.manifest
            .graphs
            .get(name)
            .map(|g| self.dir.join(&g.file))
    }

    /// Total bytes of the weight (external data) files.
    pub fn weight_bytes(&self) -> u64 {
        let m = &self.manifest;
        m.graphs
            .values()
            .filter_map(|g| g.data.as_ref())
            .filter_map(|d| m.files.get(d))
            .map(|f| f.bytes)
            .sum()
    }
}

/// Hex SHA-256 of a file, streamed.
pub fn sha256_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut h = sha2::Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("models/golden/tiny")
    }

    fn copy_bundle(to: &Path) {
        for e in std::fs::read_dir(tiny()).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }

    #[test]
    fn opens_the_golden_bundle() {
        let b = Bundle::open(tiny()).unwrap();
        assert_eq!(b.manifest().input.width, 64);
        assert_eq!(b.manifest().desc_dim, 24);
        assert!(b.weight_bytes() > 0);
        assert!(b.graph_path("pointmap").unwrap().ends_with("pointmap.onnx"));
    }

    #[test]
    fn bad_bundles_get_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        copy_bundle(d);
        let mpath = d.join("model.json");
        let orig = std::fs::read_to_string(&mpath).unwrap();
        let edit = |from: &str, to: &str| {
            assert!(orig.contains(from), "{from}");
            std::fs::write(&mpath, orig.replacen(from, to, 1)).unwrap();
            Bundle::open(d).unwrap_err().to_string()
        };
        let e = edit("\"format\": \"pointst3r-bundle\"", "\"format\": \"other\"");
        assert!(e.contains("model.json") && e.contains("`format`"), "{e}");
        let e = edit("\"version\": 1", "\"version\": 7");
        assert!(e.contains("`version`"), "{e}");
        let e = edit("\"desc_dim\": 24", "\"desc_dim\": 16");
        assert!(e.contains("desc1"), "{e}");
        let e = edit("\"name\": \"pointst3r-tiny-golden-fp32\",", "");
        assert!(e.contains("missing field `name`"), "{e}");
        // A bundle for another resolution: input size disagrees with the encoder's graph.
        let e = edit(
            "\"width\": 64,\n    \"height\": 48,\n    \"channels\"",
            "\"width\": 128,\n    \"height\": 48,\n    \"channels\"",
        );
        assert!(
            e.contains("graphs.encoder.inputs") || e.contains("desc1"),
            "{e}"
        );
        std::fs::write(&mpath, &orig).unwrap();
        Bundle::open(d).unwrap();
        // A corrupted weight file.
        let data = d.join("decoder.onnx.data");
        let mut bytes = std::fs::read(&data).unwrap();
        bytes[100] ^= 0xff;
        std::fs::write(&data, &bytes).unwrap();
        let e = Bundle::open(d).unwrap_err().to_string();
        assert!(
            e.contains("decoder.onnx.data") && e.contains("SHA-256"),
            "{e}"
        );
        Bundle::open_with(d, false).unwrap();
        bytes.pop();
        std::fs::write(&data, &bytes).unwrap();
        let e = Bundle::open_with(d, false).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        std::fs::remove_file(&data).unwrap();
        assert!(Bundle::open(d)
            .unwrap_err()
            .to_string()
            .contains("decoder.onnx.data"));
        assert!(Bundle::open(d.join("nope")).is_err());
    }
}
