//! `.npy` / `.npz` reading and writing, as numpy writes and reads them.
//!
//! Reading memory-maps the archive: an entry stored without compression (what `numpy.savez`
//! writes) is a zero-copy range of the map; a deflated entry (`numpy.savez_compressed`) is
//! inflated once into memory. The dtype comes from the `.npy` header, never from byte counts.
//! Supported dtypes: `b1`, `i1`..`i8`, `u1`..`u8`, `f2`, `f4`, `f8` (either byte order) and
//! fixed-width byte strings `S<n>`; C or Fortran order. Object arrays (which need pickle) are
//! refused with a clear error.

use std::collections::BTreeMap;
use std::io::{Cursor, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ndarray::{ArrayD, IxDyn, ShapeBuilder};

use crate::error::{Error, Result};
use crate::io::{map_file, Bytes};

/// The element type of a `.npy` array.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Bool,
    Int,
    Uint,
    Float,
    /// Fixed-width byte string (`S<n>`), NUL-padded.
    Bytes,
}

/// A parsed numpy dtype descriptor such as `<f4` or `|S12`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DType {
    pub kind: Kind,
    /// Bytes per element.
    pub size: usize,
    pub big_endian: bool,
}

impl DType {
    /// Parses a numpy `descr` string.
    pub fn parse(descr: &str) -> std::result::Result<DType, String> {
        let (order, rest) = match descr.chars().next() {
            Some(c @ ('<' | '>' | '|' | '=')) => (c, &descr[1..]),
            _ => ('=', descr),
        };
        let mut chars = rest.chars();
        let kind_char = chars
            .next()
            .ok_or_else(|| format!("empty dtype `{descr}`"))?;
        if kind_char == 'O' {
            return Err("object arrays need pickle and are not supported".into());
        }
        let size: usize = chars
            .as_str()
            .parse()
            .map_err(|_| format!("unsupported dtype `{descr}`"))?;
        let kind = match kind_char {
            'b' => Kind::Bool,
            'i' => Kind::Int,
            'u' => Kind::Uint,
            'f' => Kind::Float,
            'S' => Kind::Bytes,
            _ => return Err(format!("unsupported dtype `{descr}`")),
        };
        let valid = match kind {
            Kind::Bool => size == 1,
            Kind::Int | Kind::Uint => matches!(size, 1 | 2 | 4 | 8),
            Kind::Float => matches!(size, 2 | 4 | 8),
            Kind::Bytes => size > 0,
        };
        if !valid {
            return Err(format!("unsupported dtype `{descr}`"));
        }
        Ok(DType {
            kind,
            size,
            big_endian: order == '>',
        })
    }

    /// The numpy descriptor, e.g. `<f4`.
    pub fn descr(&self) -> String {
        let k = match self.kind {
            Kind::Bool => 'b',
            Kind::Int => 'i',
            Kind::Uint => 'u',
            Kind::Float => 'f',
            Kind::Bytes => 'S',
        };
        let order = if self.size == 1 || self.kind == Kind::Bytes {
            '|'
        } else if self.big_endian {
            '>'
        } else {
            '<'
        };
        format!("{order}{k}{}", self.size)
    }

    fn is_numeric(&self) -> bool {
        self.kind != Kind::Bytes
    }
}

/// One array as stored: dtype, shape, memory order and its raw element bytes.
#[derive(Clone, Debug)]
pub struct NpyArray {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub fortran_order: bool,
    /// Raw element bytes, `product(shape) * dtype.size` of them.
    pub data: Bytes,
}

impl NpyArray {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Element `i` (in storage order) as f64. Caller guarantees a numeric dtype and `i < len`.
    fn get_f64(&self, i: usize) -> f64 {
        let s = self.dtype.size;
        let b = &self.data[i * s..(i + 1) * s];
        macro_rules! num {
            ($t:ty) => {{
                let arr: [u8; std::mem::size_of::<$t>()] = b.try_into().expect("size checked");
                if self.dtype.big_endian {
                    <$t>::from_be_bytes(arr)
                } else {
                    <$t>::from_le_bytes(arr)
                }
            }};
        }
        match (self.dtype.kind, s) {
            (Kind::Bool, _) => f64::from(u8::from(b[0] != 0)),
            (Kind::Int, 1) => f64::from(b[0] as i8),
            (Kind::Int, 2) => f64::from(num!(i16)),
            (Kind::Int, 4) => f64::from(num!(i32)),
            (Kind::Int, 8) => num!(i64) as f64,
            (Kind::Uint, 1) => f64::from(b[0]),
            (Kind::Uint, 2) => f64::from(num!(u16)),
            (Kind::Uint, 4) => f64::from(num!(u32)),
            (Kind::Uint, 8) => num!(u64) as f64,
            (Kind::Float, 2) => {
                let bits = num!(u16);
                f64::from(half::f16::from_bits(bits))
            }
            (Kind::Float, 4) => f64::from(num!(f32)),
            (Kind::Float, 8) => num!(f64),
            _ => unreachable!("dtype validated at parse time"),
        }
    }

    /// Builds an array from elements given in storage order.
    fn shaped<T: Clone>(&self, v: Vec<T>) -> ArrayD<T> {
        let shape = IxDyn(&self.shape);
        let a = if self.fortran_order {
            ArrayD::from_shape_vec(shape.f(), v)
        } else {
            ArrayD::from_shape_vec(shape, v)
        }
        .expect("length checked at read time");
        a.as_standard_layout().into_owned()
    }

    /// The array converted to f32 (any numeric dtype), in C order.
    pub fn to_f32(&self) -> std::result::Result<ArrayD<f32>, String> {
        if !self.dtype.is_numeric() {
            return Err(format!("dtype {} is not numeric", self.dtype.descr()));
        }
        let v = (0..self.len()).map(|i| self.get_f64(i) as f32).collect();
        Ok(self.shaped(v))
    }

    /// The array converted to f64 (any numeric dtype), in C order.
    pub fn to_f64(&self) -> std::result::Result<ArrayD<f64>, String> {
        if !self.dtype.is_numeric() {
            return Err(format!("dtype {} is not numeric", self.dtype.descr()));
        }
        let v = (0..self.len()).map(|i| self.get_f64(i)).collect();
        Ok(self.shaped(v))
    }

    /// The array as bool: dtype `b1`, or an integer dtype holding only 0 and 1.
    pub fn to_bool(&self) -> std::result::Result<ArrayD<bool>, String> {
        match self.dtype.kind {
            Kind::Bool => {
                let v = self.data.iter().map(|&b| b != 0).collect();
                Ok(self.shaped(v))
            }
            Kind::Int | Kind::Uint => {
                let mut v = Vec::with_capacity(self.len());
                for i in 0..self.len() {
                    match self.get_f64(i) {
                        0.0 => v.push(false),
                        1.0 => v.push(true),
                        x => return Err(format!("expected a boolean mask, found the value {x}")),
                    }
                }
                Ok(self.shaped(v))
            }
            _ => Err(format!("dtype {} is not boolean", self.dtype.descr())),
        }
    }

    /// A 1-D array of byte strings (`S<n>`), each with its NUL padding removed.
    pub fn to_byte_strings(&self) -> std::result::Result<Vec<Bytes>, String> {
        if self.dtype.kind != Kind::Bytes {
            return Err(format!("dtype {} is not a byte string", self.dtype.descr()));
        }
        if self.shape.len() != 1 {
            return Err(format!("shape {:?}, expected one dimension", self.shape));
        }
        let s = self.dtype.size;
        Ok((0..self.len())
            .map(|i| {
                let item = &self.data[i * s..(i + 1) * s];
                let end = item.iter().rposition(|&b| b != 0).map_or(0, |p| p + 1);
                match &self.data {
                    Bytes::Mapped { map, range } => Bytes::Mapped {
                        map: map.clone(),
                        range: range.start + i * s..range.start + i * s + end,
                    },
                    Bytes::Owned(_) => Bytes::owned(item[..end].to_vec()),
                }
            })
            .collect())
    }
}

/// Parses a complete `.npy` file held in `data` (which it slices, not copies).
pub fn parse_npy(data: Bytes) -> std::result::Result<NpyArray, String> {
    let b: &[u8] = &data;
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err("not a .npy array (bad magic)".into());
    }
    let major = b[6];
    let (hlen, hstart): (usize, usize) = match major {
        1 => (usize::from(u16::from_le_bytes([b[8], b[9]])), 10),
        2 | 3 => {
            if b.len() < 12 {
                return Err("truncated .npy header".into());
            }
            (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let hend = hstart
        .checked_add(hlen)
        .filter(|&e| e <= b.len())
        .ok_or("truncated .npy header")?;
    let header = std::str::from_utf8(&b[hstart..hend]).map_err(|_| "non-UTF-8 .npy header")?;
    let descr = header_value(header, "descr").ok_or("header has no `descr`")?;
    let descr = descr.trim().trim_matches(|c| c == '\'' || c == '"');
    let dtype = DType::parse(descr)?;
    let fortran = match header_value(header, "fortran_order").map(str::trim) {
        Some("True") => true,
        Some("False") => false,
        _ => return Err("header has no valid `fortran_order`".into()),
    };
    let shape_s = header_value(header, "shape").ok_or("header has no `shape`")?;
    let shape_s = shape_s.trim();
    let inner = shape_s
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or_else(|| format!("bad shape `{shape_s}`"))?;
    let mut shape = Vec::new();
    for part in inner.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let part = part.trim_end_matches('L');
        shape.push(
            part.parse::<usize>()
                .map_err(|_| format!("bad shape `{shape_s}`"))?,
        );
    }
    let count = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or("shape overflows")?;
    let nbytes = count.checked_mul(dtype.size).ok_or("shape overflows")?;
    let avail = b.len() - hend;
    if avail < nbytes {
        return Err(format!(
            "truncated data: shape {shape:?} of {} needs {nbytes} bytes, {avail} present",
            dtype.descr()
        ));
    }
    let range = hend..hend + nbytes;
    let data = match &data {
        Bytes::Mapped { map, range: r } => Bytes::Mapped {
            map: map.clone(),
            range: r.start + range.start..r.start + range.end,
        },
        Bytes::Owned(v) => Bytes::owned(v[range].to_vec()),
    };
    Ok(NpyArray {
        dtype,
        shape,
        fortran_order: fortran,
        data,
    })
}

/// The text of `key`'s value in a numpy header dict literal (up to the next top-level comma).
fn header_value<'a>(header: &'a str, key: &str) -> Option<&'a str> {
    let pos = header
        .find(&format!("'{key}'"))
        .or_else(|| header.find(&format!("\"{key}\"")))?;
    let rest = &header[pos + key.len() + 2..];
    let rest = rest.trim_start().strip_prefix(':')?;
    let mut depth = 0i32;
    for (i, c) in rest.char_indices() {
        match c {
            '(' | '[' => depth += 1,
            ')' | ']' => depth -= 1,
            ',' | '}' if depth == 0 => return Some(&rest[..i]),
            _ => {}
        }
    }
    None
}

struct MapRef(Arc<memmap2::Mmap>);

impl AsRef<[u8]> for MapRef {
    fn as_ref(&self) -> &[u8] {
        &self.0
    }
}

/// Where one entry's `.npy` bytes live.
#[derive(Clone, Copy, Debug)]
struct Entry {
    index: usize,
    /// Offset and size of the bytes in the file when the entry is stored uncompressed.
    stored: Option<(u64, u64)>,
}

/// A `.npz` archive opened for reading.
pub struct NpzReader {
    path: PathBuf,
    map: Arc<memmap2::Mmap>,
    archive: zip::ZipArchive<Cursor<MapRef>>,
    entries: BTreeMap<String, Entry>,
}

impl NpzReader {
    /// Opens and indexes `path` (memory-mapped).
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        let map = map_file(&path)?;
        let mut archive = zip::ZipArchive::new(Cursor::new(MapRef(map.clone())))
            .map_err(|e| Error::format(&path, format!("not a valid .npz (zip) archive: {e}")))?;
        let mut entries = BTreeMap::new();
        for index in 0..archive.len() {
            let f = archive
                .by_index_raw(index)
                .map_err(|e| Error::format(&path, format!("corrupt zip entry {index}: {e}")))?;
            let name = f
                .name()
                .map_err(|e| Error::format(&path, format!("bad name of zip entry {index}: {e}")))?
                .to_string();
            let key = name.strip_suffix(".npy").unwrap_or(&name).to_string();
            let stored = (f.compression() == zip::CompressionMethod::Stored)
                .then(|| f.data_start().map(|start| (start, f.size())))
                .flatten();
            entries.insert(key, Entry { index, stored });
        }
        Ok(NpzReader {
            path,
            map,
            archive,
            entries,
        })
    }

    /// The archive's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Array names (without `.npy`), sorted.
    pub fn keys(&self) -> Vec<String> {
        self.entries.keys().cloned().collect()
    }

    /// Whether the archive holds `key`.
    pub fn contains(&self, key: &str) -> bool {
        self.entries.contains_key(key)
    }

    /// Reads array `key`; an error names the file and the key.
    pub fn read(&mut self, key: &str) -> Result<NpyArray> {
        let entry = *self
            .entries
            .get(key)
            .ok_or_else(|| Error::field(&self.path, key, "missing from the archive"))?;
        let bytes = match entry.stored {
            Some((start, size)) => {
                let start = usize::try_from(start).ok();
                let end = start.and_then(|s| s.checked_add(usize::try_from(size).ok()?));
                match (start, end) {
                    (Some(s), Some(e)) if e <= self.map.len() => Bytes::Mapped {
                        map: self.map.clone(),
                        range: s..e,
                    },
                    _ => {
                        return Err(Error::field(
                            &self.path,
                            key,
                            "entry extends past the end of the file",
                        ))
                    }
                }
            }
            None => {
                let mut f = self
                    .archive
                    .by_index(entry.index)
                    .map_err(|e| Error::field(&self.path, key, format!("corrupt entry: {e}")))?;
                let mut v = Vec::with_capacity(usize::try_from(f.size()).unwrap_or(0).min(1 << 30));
                f.read_to_end(&mut v)
                    .map_err(|e| Error::field(&self.path, key, format!("corrupt entry: {e}")))?;
                Bytes::owned(v)
            }
        };
        parse_npy(bytes).map_err(|m| Error::field(&self.path, key, m))
    }

    /// Reads `key` as f32 (any numeric dtype), checking its number of dimensions.
    pub fn read_f32(&mut self, key: &str, ndim: usize) -> Result<ArrayD<f32>> {
        let a = self.read(key)?;
        self.check_ndim(key, &a, ndim)?;
        a.to_f32().map_err(|m| Error::field(&self.path, key, m))
    }

    /// Reads `key` as f64 (any numeric dtype), checking its number of dimensions.
    pub fn read_f64(&mut self, key: &str, ndim: usize) -> Result<ArrayD<f64>> {
        let a = self.read(key)?;
        self.check_ndim(key, &a, ndim)?;
        a.to_f64().map_err(|m| Error::field(&self.path, key, m))
    }

    /// Reads `key` as bool (`b1`, or integers holding 0/1), checking its number of dimensions.
    pub fn read_bool(&mut self, key: &str, ndim: usize) -> Result<ArrayD<bool>> {
        let a = self.read(key)?;
        self.check_ndim(key, &a, ndim)?;
        a.to_bool().map_err(|m| Error::field(&self.path, key, m))
    }

    /// Reads a 1-D byte-string array (`S<n>`), e.g. encoded JPEG frames.
    pub fn read_byte_strings(&mut self, key: &str) -> Result<Vec<Bytes>> {
        let a = self.read(key)?;
        a.to_byte_strings()
            .map_err(|m| Error::field(&self.path, key, m))
    }

    fn check_ndim(&self, key: &str, a: &NpyArray, ndim: usize) -> Result<()> {
        if a.shape.len() != ndim {
            return Err(Error::field(
                &self.path,
                key,
                format!("shape {:?}, expected {ndim} dimensions", a.shape),
            ));
        }
        Ok(())
    }
}

/// An element type we can write to `.npy`.
pub trait NpyElement: Copy {
    /// The numpy descriptor.
    const DESCR: &'static str;
    /// Appends the little-endian bytes of `self`.
    fn put(self, out: &mut Vec<u8>);
}

macro_rules! npy_element {
    ($t:ty, $d:expr) => {
        impl NpyElement for $t {
            const DESCR: &'static str = $d;
            fn put(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
        }
    };
}
npy_element!(f32, "<f4");
npy_element!(f64, "<f8");
npy_element!(half::f16, "<f2");
npy_element!(u8, "|u1");
npy_element!(i8, "|i1");
npy_element!(u16, "<u2");
npy_element!(i16, "<i2");
npy_element!(i32, "<i4");
npy_element!(u32, "<u4");
npy_element!(i64, "<i8");

impl NpyElement for bool {
    const DESCR: &'static str = "|b1";
    fn put(self, out: &mut Vec<u8>) {
        out.push(u8::from(self));
    }
}

/// Encodes a complete `.npy` file (version 1.0, or 2.0 for a huge header), C order.
pub fn encode_npy<T: NpyElement>(shape: &[usize], data: &[T]) -> Vec<u8> {
    let header = npy_header(T::DESCR, shape);
    let mut out = Vec::with_capacity(header.len() + std::mem::size_of_val(data));
    out.extend_from_slice(&header);
    for &x in data {
        x.put(&mut out);
    }
    out
}

fn npy_header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let shape_s = match shape {
        [d] => format!("({d},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_s}, }}");
    // Pad with spaces so the data starts 64-byte aligned, ending with a newline (numpy's rule).
    let (prefix, version) = if dict.len() + 11 < 65536 {
        (10, 1u8)
    } else {
        (12, 2u8)
    };
    let total = (prefix + dict.len() + 1).div_ceil(64) * 64;
    while prefix + dict.len() + 1 < total {
        dict.push(' ');
    }
    dict.push('\n');
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"\x93NUMPY");
    out.push(version);
    out.push(0);
    if version == 1 {
        out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    } else {
        out.extend_from_slice(&(dict.len() as u32).to_le_bytes());
    }
    out.extend_from_slice(dict.as_bytes());
    out
}

/// Writes a `.npz` archive. Data goes to `<path>.partial` and is renamed into place by
/// [`NpzWriter::finish`], so a failed write never leaves a truncated archive at `path`.
pub struct NpzWriter {
    path: PathBuf,
    tmp: PathBuf,
    zip: zip::ZipWriter<std::io::BufWriter<std::fs::File>>,
    compress: bool,
}

impl NpzWriter {
    /// A deflate-compressed archive (like `numpy.savez_compressed`).
    pub fn create(path: impl AsRef<Path>) -> Result<Self> {
        Self::new(path.as_ref(), true)
    }

    /// An uncompressed archive (like `numpy.savez`), readable zero-copy.
    pub fn create_stored(path: impl AsRef<Path>) -> Result<Self> {
        Self::new(path.as_ref(), false)
    }

    fn new(path: &Path, compress: bool) -> Result<Self> {
        let mut tmp = path.as_os_str().to_owned();
        tmp.push(".partial");
        let tmp = PathBuf::from(tmp);
        let file = std::fs::File::create(&tmp).map_err(|e| Error::io(&tmp, e))?;
        Ok(NpzWriter {
            path: path.to_path_buf(),
            tmp,
            zip: zip::ZipWriter::new(std::io::BufWriter::new(file)),
            compress,
        })
    }

    /// Adds array `name` with `shape` and C-order `data`.
    pub fn add<T: NpyElement>(&mut self, name: &str, shape: &[usize], data: &[T]) -> Result<()> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(Error::Invalid(format!(
                "{}: array `{name}` has shape {shape:?} ({n} elements) but {} values",
                self.path.display(),
                data.len()
            )));
        }
        let bytes = encode_npy(shape, data);
        self.add_raw(name, &bytes)
    }

    /// Adds a 1-D byte-string array (`S<n>`, n = the longest item), e.g. encoded frames.
    pub fn add_byte_strings(&mut self, name: &str, items: &[&[u8]]) -> Result<()> {
        let width = items.iter().map(|i| i.len()).max().unwrap_or(0).max(1);
        let mut bytes = npy_header(&format!("|S{width}"), &[items.len()]);
        for item in items {
            bytes.extend_from_slice(item);
            bytes.resize(bytes.len() + width - item.len(), 0);
        }
        self.add_raw(name, &bytes)
    }

    fn add_raw(&mut self, name: &str, npy: &[u8]) -> Result<()> {
        let method = if self.compress {
            zip::CompressionMethod::Deflated
        } else {
            zip::CompressionMethod::Stored
        };
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(method)
            .compression_level(self.compress.then_some(1))
            .large_file(npy.len() as u64 >= u32::MAX as u64);
        let tmp = self.tmp.clone();
        self.zip
            .start_file(format!("{name}.npy"), opts)
            .map_err(|e| Error::Invalid(format!("{}: {e}", tmp.display())))?;
        self.zip.write_all(npy).map_err(|e| Error::io(&tmp, e))
    }

    /// Completes the archive and moves it to its final path.
    pub fn finish(self) -> Result<()> {
        let tmp = self.tmp;
        let w = self
            .zip
            .finish()
            .map_err(|e| Error::Invalid(format!("{}: {e}", tmp.display())))?;
        w.into_inner()
            .map_err(|e| Error::io(&tmp, e.into_error()))?
            .sync_all()
            .map_err(|e| Error::io(&tmp, e))?;
        std::fs::rename(&tmp, &self.path).map_err(|e| Error::io(&self.path, e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dtype_parsing() {
        assert_eq!(
            DType::parse("<f4").unwrap(),
            DType {
                kind: Kind::Float,
                size: 4,
                big_endian: false
            }
        );
        assert!(DType::parse(">i2").unwrap().big_endian);
        assert_eq!(DType::parse("|S7").unwrap().kind, Kind::Bytes);
        assert_eq!(DType::parse("|b1").unwrap().descr(), "|b1");
        assert!(DType::parse("|O").unwrap_err().contains("pickle"));
        assert!(DType::parse("<f3").is_err());
        assert!(DType::parse("<c8").is_err());
        assert!(DType::parse("").is_err());
    }

    #[test]
    fn npy_round_trip_all_types() {
        let a = encode_npy(&[2, 3], &[1.5f32, -2.0, 3.0, 4.0, 5.0, 6.25]);
        let p = parse_npy(Bytes::owned(a)).unwrap();
        assert_eq!(p.shape, vec![2, 3]);
        let f = p.to_f32().unwrap();
        assert_eq!(f[[1, 2]], 6.25);
        assert_eq!(f[[0, 1]], -2.0);

        let b = parse_npy(Bytes::owned(encode_npy(&[3], &[true, false, true]))).unwrap();
        assert_eq!(
            b.to_bool().unwrap().into_raw_vec_and_offset().0,
            vec![true, false, true]
        );

        let h = parse_npy(Bytes::owned(encode_npy(
            &[2],
            &[half::f16::from_f32(0.5), half::f16::INFINITY],
        )))
        .unwrap();
        let hv = h.to_f32().unwrap();
        assert_eq!(hv[[0]], 0.5);
        assert!(hv[[1]].is_infinite());

        let i = parse_npy(Bytes::owned(encode_npy(&[2], &[-7i64, 9]))).unwrap();
        assert_eq!(i.to_f64().unwrap()[[0]], -7.0);
        assert_eq!(
            i.to_bool().unwrap_err(),
            "expected a boolean mask, found the value -7"
        );
    }

    #[test]
    fn header_is_aligned() {
        for shape in [vec![1usize], vec![3, 4, 5], vec![100000, 2]] {
            let n: usize = shape.iter().product();
            let bytes = encode_npy(&shape, &vec![0u8; n]);
            assert_eq!((bytes.len() - n) % 64, 0);
            assert_eq!(bytes[bytes.len() - n - 1], b'\n');
        }
    }

    #[test]
    fn fortran_and_big_endian() {
        // A 2x3 float64 array [[1,2,3],[4,5,6]] in Fortran order, big-endian.
        let header = "{'descr': '>f8', 'fortran_order': True, 'shape': (2, 3), }";
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        for v in [1.0f64, 4.0, 2.0, 5.0, 3.0, 6.0] {
            bytes.extend_from_slice(&v.to_be_bytes());
        }
        let a = parse_npy(Bytes::owned(bytes)).unwrap().to_f64().unwrap();
        assert_eq!(
            a.into_raw_vec_and_offset().0,
            vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
        );
    }

    #[test]
    fn truncated_and_corrupt() {
        let good = encode_npy(&[4, 4], &[0f32; 16]);
        assert!(parse_npy(Bytes::owned(good[..good.len() - 1].to_vec()))
            .unwrap_err()
            .contains("truncated"));
        assert!(parse_npy(Bytes::owned(good[..20].to_vec())).is_err());
        assert!(parse_npy(Bytes::owned(b"hello world".to_vec()))
            .unwrap_err()
            .contains("magic"));
        let mut bad = good.clone();
        let pos = bad.windows(5).position(|w| w == b"shape").unwrap();
        bad[pos + 9] = b'x';
        assert!(parse_npy(Bytes::owned(bad)).is_err());
    }

    #[test]
    fn npz_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        for compress in [true, false] {
            let path = dir.path().join(format!("a{compress}.npz"));
            let mut w = if compress {
                NpzWriter::create(&path).unwrap()
            } else {
                NpzWriter::create_stored(&path).unwrap()
            };
            w.add("x", &[2, 2], &[1f32, 2.0, 3.0, 4.0]).unwrap();
            w.add("m", &[3], &[true, false, true]).unwrap();
            w.add_byte_strings("s", &[b"ab", b"", b"xyz"]).unwrap();
            assert!(w.add("bad", &[5], &[1u8, 2]).is_err());
            w.finish().unwrap();
            let mut r = NpzReader::open(&path).unwrap();
            assert_eq!(r.keys(), vec!["m", "s", "x"]);
            assert_eq!(r.read_f32("x", 2).unwrap()[[1, 0]], 3.0);
            assert!(r.read_bool("m", 1).unwrap()[[0]]);
            let s = r.read_byte_strings("s").unwrap();
            assert_eq!(&*s[2], b"xyz");
            assert_eq!(s[1].len(), 0);
            if !compress {
                assert!(matches!(s[0], Bytes::Mapped { .. }));
            }
            let e = r.read_f32("x", 3).unwrap_err().to_string();
            assert!(
                e.contains("field `x`") && e.contains("expected 3 dimensions"),
                "{e}"
            );
            let e = r.read("nope").unwrap_err().to_string();
            assert!(e.contains("`nope`") && e.contains("missing"), "{e}");
            assert!(r.read_bool("x", 2).is_err());
        }
        let junk = dir.path().join("junk.npz");
        std::fs::write(&junk, b"PK\x03\x04 not really").unwrap();
        let e = NpzReader::open(&junk).err().unwrap().to_string();
        assert!(e.contains("junk.npz"), "{e}");
    }
}
