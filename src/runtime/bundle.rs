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
    /// The files, when the bundle is compiled into the executable (`dir` is then a name).
    embedded: Option<&'static Embedded>,
}

/// A bundle compiled into the executable (the `embed-model` feature): each file's bytes, read
/// in place from the executable's mapped pages (`build.rs` writes the table).
#[derive(Debug)]
pub struct Embedded {
    /// The bundle folder's name (`pointst3r-small-int8`).
    pub name: &'static str,
    /// The folder it was compiled from (for messages).
    pub source: &'static str,
    /// `model.json` and every file it lists, by name.
    pub files: &'static [(&'static str, &'static [u8])],
}

impl Embedded {
    /// The bytes of file `name`, if the bundle has it.
    pub fn file(&self, name: &str) -> Option<&'static [u8]> {
        self.files.iter().find(|(n, _)| *n == name).map(|(_, b)| *b)
    }

    /// How the bundle is shown in messages and `info`: `<embedded pointst3r-small-int8>`.
    pub fn label(&self) -> PathBuf {
        PathBuf::from(format!("<embedded {}>", self.name))
    }
}

#[cfg(feature = "embed-model")]
mod compiled {
    include!(concat!(env!("OUT_DIR"), "/embedded.rs"));
}

/// The bundle compiled into this executable, if it was built with `--features embed-model`.
pub fn embedded() -> Option<&'static Embedded> {
    #[cfg(feature = "embed-model")]
    {
        Some(&compiled::EMBEDDED)
    }
    #[cfg(not(feature = "embed-model"))]
    {
        None
    }
}

/// The largest model.json read (real ones are a few KB).
pub const MAX_MANIFEST_BYTES: u64 = 1 << 20;

/// How far (as a ratio) a video's aspect ratio may be from a bundle's before `track` warns.
pub const ASPECT_TOLERANCE: f64 = 1.15;

/// See [`Bundle::aspect_warning`].
pub fn aspect_warning((fw, fh): (u32, u32), (w, h): (u32, u32)) -> Option<String> {
    if fw == 0 || fh == 0 || w == 0 || h == 0 {
        return None;
    }
    let frame = f64::from(fw) / f64::from(fh);
    let input = f64::from(w) / f64::from(h);
    let r = frame.max(input) / frame.min(input);
    (r > ASPECT_TOLERANCE).then(|| {
        let (axis, by) = if frame > input {
            ("horizontally", 1.0 - input / frame)
        } else {
            ("vertically", 1.0 - frame / input)
        };
        format!(
            "the frames are {fw}x{fh} (aspect {frame:.2}) but the model takes {w}x{h} ({input:.2}): \
             frames are resized without keeping the aspect ratio, squeezing the scene {axis} by \
             {:.0} %; a bundle exported for this aspect fits better (e.g. \
             `python -m pointst3r_net export --size 512x288` for 16:9 with the official 512 checkpoints)",
            by * 100.0
        )
    })
}

/// The committed default bundle at `precision` (`"fp32"`, `"fp16"` or `"int8"`; `None` is
/// fp32). For fp32 `$POINTST3R_MODEL` if set; otherwise the first of [`default_roots`] that
/// holds `pointst3r-small` (`-fp16`, `-int8` for the variants): beside the executable, in
/// its installation prefix, in the current folder, then in the source tree this crate was
/// built from. The error names every place looked. Every front end (the CLI, the Python
/// package, the C library) finds the model this way.
pub fn default_dir(precision: Option<&str>) -> Result<PathBuf> {
    default_dir_in(precision, &default_roots())
}

/// The default bundle, opened: `$POINTST3R_MODEL` (fp32) if set; else the bundle compiled into
/// the executable (`embed-model` builds) when no precision is asked for or it is the one asked
/// for; else the first folder of [`default_dir`]. The error names every place looked.
pub fn open_default(precision: Option<&str>) -> Result<Bundle> {
    open_default_in(precision, &default_roots())
}

/// [`open_default`] over given `models` folders (see [`default_dir_in`]).
pub fn open_default_in(precision: Option<&str>, roots: &[PathBuf]) -> Result<Bundle> {
    let env_set = std::env::var_os("POINTST3R_MODEL").is_some_and(|p| !p.is_empty());
    if let Some(e) = embedded() {
        let wanted = default_name(precision)?;
        let fp32 = matches!(precision, None | Some("fp32"));
        if !(env_set && fp32) && (precision.is_none() || e.name == wanted) {
            return Bundle::open_embedded(e);
        }
    }
    let dir = default_dir_in(precision, roots)?;
    Bundle::open(&dir)
}

/// The committed default bundle's folder name at `precision`.
fn default_name(precision: Option<&str>) -> Result<String> {
    match precision.unwrap_or("fp32") {
        "fp32" => Ok("pointst3r-small".into()),
        "fp16" => Ok("pointst3r-small-fp16".into()),
        "int8" => Ok("pointst3r-small-int8".into()),
        p => Err(Error::Invalid(format!(
            "precision `{p}`: the committed model comes as fp32, fp16 or int8"
        ))),
    }
}

/// [`default_dir`] over given `models` folders (in order), after `$POINTST3R_MODEL`: for
/// front ends with a place of their own (a Python package's data) to put first.
pub fn default_dir_in(precision: Option<&str>, roots: &[PathBuf]) -> Result<PathBuf> {
    let name = default_name(precision)?;
    if matches!(precision, None | Some("fp32")) {
        if let Some(p) = std::env::var_os("POINTST3R_MODEL").filter(|p| !p.is_empty()) {
            return Ok(PathBuf::from(p));
        }
    }
    find_bundle(&name, roots)
}

/// The `models` folders [`default_dir`] searches, in order: `<exe dir>/models`,
/// `<exe dir>/../share/pointst3r/models` (an installed prefix), `./models`, and the source
/// tree's `models` (the path compiled in).
pub fn default_roots() -> Vec<PathBuf> {
    let mut roots = Vec::new();
    if let Some(dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_path_buf))
    {
        roots.push(dir.join("models"));
        if let Some(prefix) = dir.parent() {
            roots.push(prefix.join("share/pointst3r/models"));
        }
    }
    roots.push(PathBuf::from("models"));
    roots.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("models"));
    roots
}

/// The first `root/name` holding a `model.json`; the error lists every place looked.
pub fn find_bundle(name: &str, roots: &[PathBuf]) -> Result<PathBuf> {
    let candidates: Vec<PathBuf> = roots.iter().map(|r| r.join(name)).collect();
    if let Some(p) = candidates.iter().find(|p| p.join("model.json").is_file()) {
        return Ok(p.clone());
    }
    Err(Error::io(
        candidates.first().map_or(Path::new(name), |p| p.as_path()),
        std::io::Error::new(
            std::io::ErrorKind::NotFound,
            format!(
                "no model given and the default bundle `{name}` is in none of the places looked \
                 ({}); set $POINTST3R_MODEL or pass a bundle folder",
                candidates
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        ),
    ))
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
        if !dir.exists() {
            return Err(Error::io(
                &dir,
                std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "no such model bundle (a folder holding model.json)",
                ),
            ));
        }
        if !dir.is_dir() {
            return Err(Error::format(
                &dir,
                "a model bundle must be a folder holding model.json",
            ));
        }
        let mpath = dir.join("model.json");
        let len = std::fs::metadata(&mpath)
            .map_err(|e| Error::io(&mpath, e))?
            .len();
        if len > MAX_MANIFEST_BYTES {
            return Err(Error::format(
                &mpath,
                format!("{len} bytes: not a model.json (at most {MAX_MANIFEST_BYTES})"),
            ));
        }
        let text = std::fs::read_to_string(&mpath).map_err(|e| Error::io(&mpath, e))?;
        let manifest: Manifest = serde_json::from_str(&text).map_err(|e| {
            // serde_json names the missing or mistyped member in its message.
            Error::format(&mpath, format!("invalid model.json: {e}"))
        })?;
        let b = Bundle {
            dir,
            manifest,
            embedded: None,
        };
        b.validate(&mpath)?;
        b.check_files(verify)?;
        b.check_graph_references()?;
        Ok(b)
    }

    /// Opens a bundle compiled into the executable ([`embedded`]), validating it as
    /// [`Bundle::open`] does a folder: every listed file present at its size and SHA-256.
    pub fn open_embedded(e: &'static Embedded) -> Result<Self> {
        let dir = e.label();
        let mpath = dir.join("model.json");
        let bytes = e
            .file("model.json")
            .ok_or_else(|| Error::format(&mpath, "not compiled in"))?;
        let text = std::str::from_utf8(bytes)
            .map_err(|err| Error::format(&mpath, format!("not UTF-8 ({err})")))?;
        let manifest: Manifest = serde_json::from_str(text)
            .map_err(|err| Error::format(&mpath, format!("invalid model.json: {err}")))?;
        let b = Bundle {
            dir,
            manifest,
            embedded: Some(e),
        };
        b.validate(&mpath)?;
        let checks: Vec<Result<()>> = {
            use rayon::prelude::*;
            let files: Vec<_> = b.manifest.files.iter().collect();
            files
                .into_par_iter()
                .map(|(name, spec)| {
                    let path = b.dir.join(name);
                    let data = e.file(name).ok_or_else(|| {
                        Error::field(
                            b.manifest_path(),
                            "files",
                            format!("`{name}` is not compiled in"),
                        )
                    })?;
                    if data.len() as u64 != spec.bytes {
                        return Err(Error::format(
                            &path,
                            format!("{} bytes, model.json says {}", data.len(), spec.bytes),
                        ));
                    }
                    let got = sha256_bytes(data);
                    if !got.eq_ignore_ascii_case(&spec.sha256) {
                        return Err(Error::format(
                            &path,
                            format!("SHA-256 {got}, model.json says {}", spec.sha256),
                        ));
                    }
                    Ok(())
                })
                .collect()
        };
        checks.into_iter().collect::<Result<()>>()?;
        b.check_graph_references()?;
        Ok(b)
    }

    /// The files, when the bundle is compiled into the executable.
    pub fn embedded(&self) -> Option<&'static Embedded> {
        self.embedded
    }

    /// The bytes of `model.json` as opened.
    pub fn manifest_bytes(&self) -> Result<std::borrow::Cow<'static, [u8]>> {
        match self.embedded {
            Some(e) => Ok(std::borrow::Cow::Borrowed(
                e.file("model.json").expect("checked by open_embedded"),
            )),
            None => {
                let p = self.manifest_path();
                Ok(std::borrow::Cow::Owned(
                    std::fs::read(&p).map_err(|e| Error::io(&p, e))?,
                ))
            }
        }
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
            if !m.graphs.contains_key(g) {
                return f("graphs", format!("no `{g}` graph"));
            }
        }
        for (g, spec) in &m.graphs {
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
        let dir = std::fs::canonicalize(&self.dir).map_err(|e| Error::io(&self.dir, e))?;
        let mut to_hash = Vec::new();
        for (name, spec) in &self.manifest.files {
            let mut parts = Path::new(name).components();
            let plain = matches!(
                (parts.next(), parts.next()),
                (Some(std::path::Component::Normal(_)), None)
            ) && !name.contains('\\');
            if !plain {
                return Err(Error::field(
                    self.manifest_path(),
                    "files",
                    format!("`{name}` is not a plain file name inside the bundle folder"),
                ));
            }
            let path = self.dir.join(name);
            // A listed file may be a link (a shared weights cache), but not to outside the
            // bundle's folder: a bundle is data from outside and must not read other files.
            let real = std::fs::canonicalize(&path).map_err(|e| Error::io(&path, e))?;
            if !real.starts_with(&dir) {
                return Err(Error::format(
                    &path,
                    format!(
                        "links to {}, outside the bundle folder {}",
                        real.display(),
                        dir.display()
                    ),
                ));
            }
            let meta = std::fs::metadata(&path).map_err(|e| Error::io(&path, e))?;
            if !meta.is_file() {
                return Err(Error::format(&path, "not a regular file"));
            }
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
                to_hash.push((real, meta, spec));
            }
        }
        // Files verified before, unchanged since (same size and modification time), are not
        // hashed again; the others are hashed in parallel.
        let mut record = super::verified::Record::load();
        let results: Vec<Result<Option<(PathBuf, std::fs::Metadata, String)>>> = {
            use rayon::prelude::*;
            to_hash
                .into_par_iter()
                .map(|(real, meta, spec)| {
                    if record.is_verified(&real, &meta, &spec.sha256) {
                        return Ok(None);
                    }
                    let got = sha256_file(&real)?;
                    if !got.eq_ignore_ascii_case(&spec.sha256) {
                        return Err(Error::format(
                            &real,
                            format!(
                                "SHA-256 {got}, model.json says {} (corrupt or replaced?)",
                                spec.sha256
                            ),
                        ));
                    }
                    Ok(Some((real, meta, got)))
                })
                .collect()
        };
        let mut fresh = false;
        for r in results {
            if let Some((real, meta, sha)) = r? {
                fresh |= record.insert(&real, &meta, &sha);
            }
        }
        if fresh {
            record.save();
        }
        Ok(())
    }

    /// Every graph's external data must be a listed (so size-checked, checksummed) file of
    /// the bundle, and every tensor's bytes inside it: tract would otherwise follow a
    /// `location` anywhere (`../`, absolute paths).
    fn check_graph_references(&self) -> Result<()> {
        for (g, spec) in &self.manifest.graphs {
            let path = self.dir.join(&spec.file);
            let refs = match self.embedded {
                Some(e) => pointst3r_quantize::onnx_io::external_refs_in(
                    &path,
                    e.file(&spec.file).expect("listed files are compiled in"),
                )?,
                None => pointst3r_quantize::onnx_io::external_refs(&path)?,
            };
            for r in refs {
                let field = format!("initializer `{}` external_data", r.tensor);
                let Some(file) = self.manifest.files.get(&r.location) else {
                    return Err(Error::field(
                        &path,
                        field,
                        format!(
                            "location `{}` is not one of the bundle's files listed in model.json \
                             (graph `{g}`)",
                            r.location
                        ),
                    ));
                };
                let end = r.length.and_then(|l| r.offset.checked_add(l));
                if r.offset > file.bytes
                    || end.is_some_and(|e| e > file.bytes)
                    || (r.length.is_some() && end.is_none())
                {
                    return Err(Error::field(
                        &path,
                        field,
                        format!(
                            "bytes {}..{} of `{}`, which has {}",
                            r.offset,
                            r.length
                                .map_or("end".to_string(), |l| (r.offset as u128 + l as u128)
                                    .to_string()),
                            r.location,
                            file.bytes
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

    /// The input size the network was exported for (width, height).
    pub fn input_size(&self) -> (u32, u32) {
        (self.manifest.input.width, self.manifest.input.height)
    }

    /// A warning when frames of `frame` size (width, height) have an aspect ratio far (more
    /// than [`ASPECT_TOLERANCE`]) from the bundle's input: frames are resized to the input
    /// size without keeping the aspect ratio, so the network sees a squeezed scene.
    pub fn aspect_warning(&self, frame: (u32, u32)) -> Option<String> {
        aspect_warning(frame, self.input_size())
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

/// Hex SHA-256 of bytes in memory.
pub fn sha256_bytes(data: &[u8]) -> String {
    super::verified::count_hash();
    let digest = sha2::Sha256::digest(data);
    digest.iter().map(|b| format!("{b:02x}")).collect()
}

/// Hex SHA-256 of a file, streamed.
pub fn sha256_file(path: &Path) -> Result<String> {
    super::verified::count_hash();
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

    #[test]
    fn default_bundle_search_order_and_error() {
        let t = tempfile::tempdir().unwrap();
        let (a, b) = (t.path().join("a"), t.path().join("b"));
        for (root, tag) in [(&a, "a"), (&b, "b")] {
            std::fs::create_dir_all(root.join("pointst3r-small-int8")).unwrap();
            std::fs::write(root.join("pointst3r-small-int8/model.json"), tag).unwrap();
        }
        // A folder without model.json does not count; the first root holding it wins.
        std::fs::create_dir_all(a.join("pointst3r-small")).unwrap();
        std::fs::create_dir_all(b.join("pointst3r-small")).unwrap();
        std::fs::write(b.join("pointst3r-small/model.json"), "b").unwrap();
        let roots = [a.clone(), b.clone()];
        assert_eq!(
            find_bundle("pointst3r-small-int8", &roots).unwrap(),
            a.join("pointst3r-small-int8")
        );
        assert_eq!(
            find_bundle("pointst3r-small", &roots).unwrap(),
            b.join("pointst3r-small")
        );
        assert_eq!(
            default_dir_in(Some("int8"), &roots[1..]).unwrap(),
            b.join("pointst3r-small-int8")
        );
        let e = find_bundle("pointst3r-small-fp16", &roots)
            .unwrap_err()
            .to_string();
        for root in &roots {
            let place = root.join("pointst3r-small-fp16").display().to_string();
            assert!(e.contains(&place), "{e} does not name {place}");
        }
        assert!(e.contains("POINTST3R_MODEL"), "{e}");
        assert!(default_dir_in(Some("fp64"), &roots).is_err());
        // The default places: beside the executable first, the source tree last.
        let d = default_roots();
        let exe = std::env::current_exe().unwrap();
        assert_eq!(d[0], exe.parent().unwrap().join("models"));
        assert_eq!(
            d.last().unwrap(),
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("models")
        );
    }

    #[test]
    fn aspect_warning_by_hand() {
        // 4:3 frames on a 4:3 bundle, and small differences: no warning.
        assert_eq!(aspect_warning((640, 480), (256, 192)), None);
        assert_eq!(aspect_warning((720, 480), (512, 384)), None); // 1.5 / 1.33 = 1.125
        assert_eq!(aspect_warning((854, 480), (512, 288)), None);
        // 16:9 on 4:3: squeezed horizontally by 1 - (4/3) / (16/9) = 25 %.
        let w = aspect_warning((1920, 1080), (256, 192)).unwrap();
        assert!(w.contains("1920x1080") && w.contains("256x192"), "{w}");
        assert!(w.contains("horizontally by 25 %"), "{w}");
        // Portrait 9:16 on 4:3: vertically, 1 - (9/16) / (4/3) = 58 %.
        let w = aspect_warning((1080, 1920), (512, 384)).unwrap();
        assert!(w.contains("vertically by 58 %"), "{w}");
        assert_eq!(aspect_warning((0, 10), (256, 192)), None);
    }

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

    /// Rewrites the checksum and size of `name` in `d`'s model.json after an edit.
    fn relist(d: &Path, name: &str) {
        let mpath = d.join("model.json");
        let mut m: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
        let p = d.join(name);
        m["files"][name]["sha256"] = sha256_file(&p).unwrap().into();
        m["files"][name]["bytes"] = std::fs::metadata(&p).unwrap().len().into();
        std::fs::write(&mpath, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    }

    #[test]
    fn nothing_outside_the_bundle_folder_is_read() {
        let dir = tempfile::tempdir().unwrap();
        let d = &dir.path().join("b");
        std::fs::create_dir(d).unwrap();
        copy_bundle(d);
        // An ONNX graph whose external data points out of the folder (same-length name, so
        // the protobuf stays valid), with model.json updated to match the edited graph.
        let enc = d.join("encoder.onnx");
        let orig = std::fs::read(&enc).unwrap();
        let (from, to) = (b"encoder.onnx.data", b"../encoder.onnx.d");
        let mut evil = orig.clone();
        let mut hits = 0;
        let mut i = 0;
        while let Some(k) = evil[i..].windows(from.len()).position(|w| w == from) {
            evil[i + k..i + k + from.len()].copy_from_slice(to);
            i += k + from.len();
            hits += 1;
        }
        assert!(hits > 0);
        std::fs::write(&enc, &evil).unwrap();
        relist(d, "encoder.onnx");
        std::fs::copy(
            d.join("encoder.onnx.data"),
            dir.path().join("encoder.onnx.d"),
        )
        .unwrap();
        let e = Bundle::open(d).unwrap_err().to_string();
        assert!(
            e.contains("encoder.onnx") && e.contains("location `../encoder.onnx.d`"),
            "{e}"
        );
        std::fs::write(&enc, &orig).unwrap();
        relist(d, "encoder.onnx");
        Bundle::open(d).unwrap();
        // A listed file that is a link to outside the folder.
        #[cfg(unix)]
        {
            let data = d.join("decoder.onnx.data");
            let outside = dir.path().join("decoder.onnx.data");
            std::fs::rename(&data, &outside).unwrap();
            std::os::unix::fs::symlink(&outside, &data).unwrap();
            let e = Bundle::open(d).unwrap_err().to_string();
            assert!(e.contains("outside the bundle folder"), "{e}");
            // A link inside the folder is fine.
            std::fs::remove_file(&data).unwrap();
            std::fs::rename(&outside, d.join("weights.bin")).unwrap();
            std::os::unix::fs::symlink("weights.bin", &data).unwrap();
            Bundle::open(d).unwrap();
        }
        // File names that are paths.
        let mpath = d.join("model.json");
        let text = std::fs::read_to_string(&mpath).unwrap();
        for bad in [
            "../decoder.onnx",
            "/etc/decoder.onnx",
            "sub/decoder.onnx",
            "./decoder.onnx",
        ] {
            std::fs::write(
                &mpath,
                text.replace("\"decoder.onnx\"", &format!("\"{bad}\"")),
            )
            .unwrap();
            let e = Bundle::open(d).unwrap_err().to_string();
            assert!(e.contains("model.json") && e.contains(bad), "{bad}: {e}");
        }
        // A model.json far too big to be one.
        std::fs::write(&mpath, vec![b' '; (MAX_MANIFEST_BYTES + 1) as usize]).unwrap();
        let e = Bundle::open(d).unwrap_err().to_string();
        assert!(e.contains("not a model.json"), "{e}");
    }
}
