//! A small unpickler for the pickles that TAP-Vid datasets ship: protocols 2 to 5 as CPython's
//! `pickle` and numpy write them.
//!
//! It understands the plain data opcodes (dicts, lists, tuples, sets, str, bytes, bytearray,
//! ints, floats, bools, None), the memo, framing, and exactly these callables:
//!
//! - numpy arrays: `numpy.core.multiarray._reconstruct` (numpy 2: `numpy._core.multiarray`)
//!   with BUILD state `(1, shape, dtype, fortran, raw)`, and protocol 5's
//!   `numpy.core.numeric._frombuffer` / `numpy._core.numeric._frombuffer`
//!   `(buffer, dtype, shape, order)`; numpy scalars (`multiarray.scalar`);
//! - `numpy.dtype` with its BUILD state (byte order kept);
//! - `_codecs.encode` (how protocol 2 writes `bytes`), `bytes`, `bytearray`,
//!   `collections.OrderedDict`.
//!
//! Any other GLOBAL is an error naming it. Out-of-band buffers (`NEXT_BUFFER`) are rejected.
//!
//! Byte strings and array data are not copied: when the input is a memory map
//! ([`load`]), they are [`Bytes::Mapped`] ranges of it. Every length read from the file is
//! checked against the bytes that remain, so a truncated or corrupt file gives an
//! [`Error::Format`] naming the file, never a panic or a huge allocation.

use std::collections::HashMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::io::{map_file, Bytes};

/// A value read from a pickle.
#[derive(Clone, Debug)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    /// `bytes` and `bytearray`.
    Bytes(Bytes),
    List(Vec<Value>),
    Tuple(Vec<Value>),
    /// Sets and frozensets, in file order.
    Set(Vec<Value>),
    /// Dicts (and OrderedDicts), in insertion order. A key set twice keeps its last value.
    Dict(Vec<(Value, Value)>),
    Array(NdArray),
}

impl Value {
    /// A short name of the value's type, for error messages.
    pub fn type_name(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::List(_) => "list",
            Value::Tuple(_) => "tuple",
            Value::Set(_) => "set",
            Value::Dict(_) => "dict",
            Value::Array(_) => "numpy array",
        }
    }

    /// The value of `key` in a dict with string keys.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => items
                .iter()
                .rev()
                .find(|(k, _)| matches!(k, Value::Str(s) if s == key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    pub fn as_array(&self) -> Option<&NdArray> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
}

/// Byte order of a dtype.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Endian {
    Little,
    Big,
    /// `|`: not applicable (one-byte types, byte strings, objects).
    NotApplicable,
}

/// A numpy dtype: kind (`b`, `u`, `i`, `f`, `S`, `O`, ...), item size and byte order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Dtype {
    pub kind: char,
    pub itemsize: usize,
    pub endian: Endian,
}

impl Dtype {
    /// Parses a numpy type string: `<f4`, `|b1`, `u1`, `S12`, `O8`, `>i2`...
    pub fn parse(descr: &str) -> Option<Dtype> {
        let (endian, rest) = match descr.as_bytes().first()? {
            b'<' | b'=' => (Some(Endian::Little), &descr[1..]),
            b'>' => (Some(Endian::Big), &descr[1..]),
            b'|' => (Some(Endian::NotApplicable), &descr[1..]),
            _ => (None, descr),
        };
        let mut chars = rest.chars();
        let kind = chars.next()?;
        if !kind.is_ascii_alphabetic() {
            return None;
        }
        let digits = chars.as_str();
        let itemsize = if digits.is_empty() {
            match kind {
                'O' => 8,
                '?' => 1,
                _ => return None,
            }
        } else {
            digits.parse().ok()?
        };
        let kind = if kind == '?' { 'b' } else { kind };
        let endian = endian.unwrap_or(if itemsize <= 1 || matches!(kind, 'S' | 'O' | 'V') {
            Endian::NotApplicable
        } else {
            Endian::Little
        });
        Some(Dtype {
            kind,
            itemsize,
            endian,
        })
    }

    /// numpy's string for it: `<f4`, `|u1`, `|S12`, `|O`.
    pub fn descr(&self) -> String {
        let e = match self.endian {
            Endian::Little => '<',
            Endian::Big => '>',
            Endian::NotApplicable => '|',
        };
        if self.kind == 'O' {
            return "|O".into();
        }
        format!("{e}{}{}", self.kind, self.itemsize)
    }
}

/// The elements of an array.
#[derive(Clone, Debug)]
pub enum ArrayData {
    /// Raw element bytes, C order unless [`NdArray::fortran`].
    Raw(Bytes),
    /// Object arrays (`dtype=object`): one value per element, C order unless fortran.
    Objects(Vec<Value>),
}

/// A numpy array read from a pickle.
#[derive(Clone, Debug)]
pub struct NdArray {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    /// Elements are stored in Fortran (column-major) order.
    pub fortran: bool,
    pub data: ArrayData,
}

impl NdArray {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .unwrap_or(usize::MAX)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The raw bytes of a C-ordered (or at most one-dimensional) array of fixed-size items.
    pub fn raw_c_order(&self) -> Option<&Bytes> {
        match &self.data {
            ArrayData::Raw(b)
                if !self.fortran || self.shape.iter().filter(|&&d| d > 1).count() <= 1 =>
            {
                Some(b)
            }
            _ => None,
        }
    }

    fn map_raw<T: Copy + Default>(
        &self,
        source: &Path,
        field: &str,
        conv: impl Fn(&[u8]) -> Option<T>,
    ) -> Result<Vec<T>> {
        let bad = |m: String| Error::field(source, field, m);
        let ArrayData::Raw(raw) = &self.data else {
            return Err(bad(format!(
                "dtype {} (an object array) where numbers were expected",
                self.dtype.descr()
            )));
        };
        let n = self.len();
        let size = self.dtype.itemsize;
        if size == 0 || n.checked_mul(size) != Some(raw.len()) {
            return Err(bad(format!(
                "array data is {} bytes, expected {n} x {size}",
                raw.len()
            )));
        }
        let mut out = Vec::with_capacity(n);
        for item in raw.chunks_exact(size) {
            out.push(conv(item).ok_or_else(|| {
                bad(format!(
                    "unsupported dtype {} for numbers",
                    self.dtype.descr()
                ))
            })?);
        }
        Ok(if self.fortran {
            fortran_to_c(&out, &self.shape)
        } else {
            out
        })
    }

    /// The elements as f64, C order. Accepts bool, signed/unsigned ints and f2/f4/f8.
    pub fn to_f64(&self, source: &Path, field: &str) -> Result<Vec<f64>> {
        let d = self.dtype.clone();
        self.map_raw(source, field, move |b| element_f64(&d, b))
    }

    /// The elements as f32, C order (see [`NdArray::to_f64`]).
    pub fn to_f32(&self, source: &Path, field: &str) -> Result<Vec<f32>> {
        let d = self.dtype.clone();
        self.map_raw(source, field, move |b| element_f64(&d, b).map(|v| v as f32))
    }

    /// The elements as bools (non-zero is true), C order.
    pub fn to_bool(&self, source: &Path, field: &str) -> Result<Vec<bool>> {
        let d = self.dtype.clone();
        self.map_raw(source, field, move |b| element_f64(&d, b).map(|v| v != 0.0))
    }

    /// The items of a byte-string array (`S<n>`, trailing NULs removed as numpy does) or of an
    /// object array of bytes, C order. Not copied when the array data is mapped.
    pub fn byte_strings(&self, source: &Path, field: &str) -> Result<Vec<Bytes>> {
        let bad = |m: String| Error::field(source, field, m);
        match &self.data {
            ArrayData::Raw(raw) if self.dtype.kind == 'S' => {
                let n = self.len();
                let size = self.dtype.itemsize;
                if n > 0 && (size == 0 || n.checked_mul(size) != Some(raw.len())) {
                    return Err(bad(format!(
                        "array data is {} bytes, expected {n} x {size}",
                        raw.len()
                    )));
                }
                let mut out = Vec::with_capacity(n);
                for i in 0..n {
                    let item = &raw[i * size..(i + 1) * size];
                    let len = item.iter().rposition(|&c| c != 0).map_or(0, |p| p + 1);
                    out.push(sub_bytes(raw, i * size..i * size + len));
                }
                Ok(if self.fortran {
                    fortran_to_c(&out, &self.shape)
                } else {
                    out
                })
            }
            ArrayData::Objects(items) => {
                let mut out = Vec::with_capacity(items.len());
                for (i, v) in items.iter().enumerate() {
                    match v {
                        Value::Bytes(b) => out.push(b.clone()),
                        other => {
                            return Err(bad(format!(
                                "item {i} of the object array is {}, expected bytes",
                                other.type_name()
                            )))
                        }
                    }
                }
                Ok(if self.fortran {
                    fortran_to_c(&out, &self.shape)
                } else {
                    out
                })
            }
            _ => Err(bad(format!(
                "dtype {}, expected byte strings (S) or objects",
                self.dtype.descr()
            ))),
        }
    }
}

fn element_f64(d: &Dtype, b: &[u8]) -> Option<f64> {
    fn arr<const N: usize>(b: &[u8], big: bool) -> Option<[u8; N]> {
        let mut a: [u8; N] = b.try_into().ok()?;
        if big {
            a.reverse();
        }
        Some(a)
    }
    let big = d.endian == Endian::Big;
    Some(match (d.kind, d.itemsize) {
        ('b', 1) => f64::from(u8::from(b[0] != 0)),
        ('u', 1) => f64::from(b[0]),
        ('i', 1) => f64::from(b[0] as i8),
        ('u', 2) => f64::from(u16::from_le_bytes(arr(b, big)?)),
        ('i', 2) => f64::from(i16::from_le_bytes(arr(b, big)?)),
        ('u', 4) => f64::from(u32::from_le_bytes(arr(b, big)?)),
        ('i', 4) => f64::from(i32::from_le_bytes(arr(b, big)?)),
        ('u', 8) => u64::from_le_bytes(arr(b, big)?) as f64,
        ('i', 8) => i64::from_le_bytes(arr(b, big)?) as f64,
        ('f', 2) => f64::from(half::f16::from_bits(u16::from_le_bytes(arr(b, big)?))),
        ('f', 4) => f64::from(f32::from_le_bytes(arr(b, big)?)),
        ('f', 8) => f64::from_le_bytes(arr(b, big)?),
        _ => return None,
    })
}

/// Reorders elements stored column-major into row-major order.
fn fortran_to_c<T: Clone>(v: &[T], shape: &[usize]) -> Vec<T> {
    let n = v.len();
    let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if shape.len() <= 1 || n == 0 || count != Some(n) {
        return v.to_vec();
    }
    // Fortran strides, in elements.
    let mut fstride = vec![1usize; shape.len()];
    for k in 1..shape.len() {
        fstride[k] = fstride[k - 1] * shape[k - 1];
    }
    let mut idx = vec![0usize; shape.len()];
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let off: usize = idx.iter().zip(&fstride).map(|(i, s)| i * s).sum();
        out.push(v[off].clone());
        for k in (0..shape.len()).rev() {
            idx[k] += 1;
            if idx[k] < shape[k] {
                break;
            }
            idx[k] = 0;
        }
    }
    out
}

/// A sub-range of `b`: another range of the same map, or a copy for owned bytes.
pub(crate) fn sub_bytes(b: &Bytes, r: Range<usize>) -> Bytes {
    match b {
        Bytes::Mapped { map, range } => Bytes::Mapped {
            map: map.clone(),
            range: range.start + r.start..range.start + r.end,
        },
        Bytes::Owned(v) => Bytes::owned(v[r].to_vec()),
    }
}

/// Memory-maps `path` and unpickles it.
pub fn load(path: &Path) -> Result<Value> {
    let map = map_file(path)?;
    let len = map.len();
    parse(&Bytes::Mapped { map, range: 0..len }, path)
}

/// Unpickles `data`; `path` names it in errors.
pub fn parse(data: &Bytes, path: &Path) -> Result<Value> {
    let mut u = Unpickler {
        data,
        buf: data,
        pos: 0,
        path: path.to_path_buf(),
        arena: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
    };
    let top = u.run()?;
    let mut budget = data.len().saturating_mul(4).saturating_add(1 << 20);
    u.resolve(top, 0, &mut budget)
}

/// Peeks at the structure of a pickle without resolving it: true when it looks like a
/// TAP-Vid Kinetics shard (a list or dict of records whose `video` is an array of byte strings
/// or objects) rather than a DAVIS-style pickle of uint8 videos.
pub fn looks_like_kinetics(v: &Value) -> bool {
    let first = match v {
        Value::List(items) => items.first(),
        Value::Dict(items) => items.first().map(|(_, v)| v),
        _ => None,
    };
    match first.and_then(|r| r.get("video")) {
        Some(Value::Array(a)) => a.dtype.kind == 'S' || a.dtype.kind == 'O',
        Some(Value::List(_)) | Some(Value::Tuple(_)) => true,
        _ => false,
    }
}

type Id = usize;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Global {
    Reconstruct,
    FromBuffer,
    Ndarray,
    Dtype,
    Scalar,
    CodecsEncode,
    BytesType,
    ByteArrayType,
    OrderedDict,
}

impl Global {
    fn lookup(module: &str, name: &str) -> Option<Global> {
        Some(match (module, name) {
            ("numpy.core.multiarray" | "numpy._core.multiarray", "_reconstruct") => {
                Global::Reconstruct
            }
            ("numpy.core.multiarray" | "numpy._core.multiarray", "scalar") => Global::Scalar,
            ("numpy.core.numeric" | "numpy._core.numeric", "_frombuffer") => Global::FromBuffer,
            ("numpy", "ndarray") => Global::Ndarray,
            ("numpy", "dtype") => Global::Dtype,
            ("_codecs", "encode") => Global::CodecsEncode,
            ("builtins" | "__builtin__", "bytes") => Global::BytesType,
            ("builtins" | "__builtin__", "bytearray") => Global::ByteArrayType,
            ("collections", "OrderedDict") => Global::OrderedDict,
            _ => return None,
        })
    }
}

#[derive(Clone, Debug)]
enum Obj {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Bytes),
    List(Vec<Id>),
    Tuple(Vec<Id>),
    Set(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    Global(Global),
    Dtype(Dtype),
    /// `_reconstruct(...)` awaiting its BUILD state.
    PendingArray,
    Array {
        dtype: Dtype,
        shape: Vec<usize>,
        fortran: bool,
        data: ArrArg,
    },
}

#[derive(Clone, Debug)]
enum ArrArg {
    Raw(Bytes),
    Objects(Vec<Id>),
}

struct Unpickler<'a> {
    data: &'a Bytes,
    buf: &'a [u8],
    pos: usize,
    path: PathBuf,
    arena: Vec<Obj>,
    stack: Vec<Id>,
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
}

const MAX_DEPTH: usize = 200;
/// Bound on objects, stack entries, marks and memo entries: TAP-Vid pickles hold thousands,
/// and this keeps a hostile file of one-byte opcodes from exhausting memory.
const MAX_OBJECTS: usize = 1 << 22;

impl Unpickler<'_> {
    fn err(&self, msg: impl std::fmt::Display) -> Error {
        Error::format(&self.path, format!("pickle: {msg} (byte {})", self.pos))
    }

    fn take(&mut self, n: usize) -> Result<Range<usize>> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| {
                self.err(format!(
                    "truncated: {n} bytes needed, {} left",
                    self.buf.len() - self.pos
                ))
            })?;
        let r = self.pos..end;
        self.pos = end;
        Ok(r)
    }

    fn u8(&mut self) -> Result<u8> {
        let r = self.take(1)?;
        Ok(self.buf[r.start])
    }

    fn le<const N: usize>(&mut self) -> Result<[u8; N]> {
        let r = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(&self.buf[r]);
        Ok(a)
    }

    fn len_u32(&mut self) -> Result<usize> {
        Ok(u32::from_le_bytes(self.le()?) as usize)
    }

    fn len_u64(&mut self) -> Result<usize> {
        let n = u64::from_le_bytes(self.le()?);
        usize::try_from(n).map_err(|_| self.err(format!("length {n} too large")))
    }

    fn line(&mut self) -> Result<&str> {
        let rest = &self.buf[self.pos..];
        let nl = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or_else(|| self.err("truncated: end of line expected"))?;
        let start = self.pos;
        self.pos += nl + 1;
        std::str::from_utf8(&self.buf[start..start + nl]).map_err(|_| {
            Error::format(
                &self.path,
                format!("pickle: line at byte {start} is not UTF-8"),
            )
        })
    }

    fn new_obj(&mut self, o: Obj) -> Id {
        self.arena.push(o);
        self.arena.len() - 1
    }

    fn push(&mut self, o: Obj) {
        let id = self.new_obj(o);
        self.stack.push(id);
    }

    fn pop(&mut self) -> Result<Id> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err("stack underflow"));
        }
        self.stack.pop().ok_or_else(|| self.err("stack underflow"))
    }

    fn top(&self) -> Result<Id> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err("stack underflow"));
        }
        self.stack
            .last()
            .copied()
            .ok_or_else(|| self.err("stack underflow"))
    }

    fn pop_mark(&mut self) -> Result<Vec<Id>> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| self.err("no MARK on the stack"))?;
        Ok(self.stack.split_off(m))
    }

    fn string(&mut self, r: Range<usize>) -> Result<Obj> {
        let s =
            std::str::from_utf8(&self.buf[r]).map_err(|_| self.err("str is not valid UTF-8"))?;
        Ok(Obj::Str(s.to_owned()))
    }

    fn bytes(&self, r: Range<usize>) -> Obj {
        Obj::Bytes(sub_bytes(self.data, r))
    }

    fn memo_put(&mut self, key: u64) -> Result<()> {
        let id = self.top()?;
        self.memo.insert(key, id);
        Ok(())
    }

    fn memo_get(&mut self, key: u64) -> Result<()> {
        let id = *self
            .memo
            .get(&key)
            .ok_or_else(|| self.err(format!("memo key {key} not defined")))?;
        self.stack.push(id);
        Ok(())
    }

    fn run(&mut self) -> Result<Id> {
        loop {
            if self.arena.len() > MAX_OBJECTS
                || self.stack.len() > MAX_OBJECTS
                || self.marks.len() > MAX_OBJECTS
                || self.memo.len() > MAX_OBJECTS
            {
                return Err(self.err(format!(
                    "more than {MAX_OBJECTS} objects: not a dataset pickle we can read"
                )));
            }
            let op = self.u8()?;
            match op {
                0x80 => {
                    // PROTO
                    let p = self.u8()?;
                    if p > 5 {
                        return Err(self.err(format!("unsupported pickle protocol {p}")));
                    }
                }
                0x95 => {
                    // FRAME: a length prefix; the frame's opcodes follow inline.
                    let n = self.len_u64()?;
                    if n > self.buf.len() - self.pos {
                        return Err(self.err(format!(
                            "truncated: frame of {n} bytes, {} left",
                            self.buf.len() - self.pos
                        )));
                    }
                }
                b'.' => {
                    // STOP
                    let top = self.pop()?;
                    return Ok(top);
                }
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    if self.marks.last() == Some(&self.stack.len()) {
                        self.marks.pop();
                    } else {
                        self.pop()?;
                    }
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let t = self.top()?;
                    self.stack.push(t);
                }
                b'N' => self.push(Obj::None),
                0x88 => self.push(Obj::Bool(true)),
                0x89 => self.push(Obj::Bool(false)),
                b'J' => {
                    let v = i32::from_le_bytes(self.le()?);
                    self.push(Obj::Int(v.into()));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Obj::Int(v.into()));
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.le()?);
                    self.push(Obj::Int(v.into()));
                }
                0x8a | 0x8b => {
                    // LONG1 / LONG4: little-endian two's complement of n bytes.
                    let n = if op == 0x8a {
                        self.u8()? as usize
                    } else {
                        self.len_u32()?
                    };
                    let r = self.take(n)?;
                    let b = &self.buf[r];
                    let v = if b.is_empty() {
                        0
                    } else if b.len() <= 8 {
                        let neg = b[b.len() - 1] & 0x80 != 0;
                        let mut a = [if neg { 0xff } else { 0 }; 8];
                        a[..b.len()].copy_from_slice(b);
                        i64::from_le_bytes(a)
                    } else {
                        return Err(self.err(format!("integer of {n} bytes is too large")));
                    };
                    self.push(Obj::Int(v));
                }
                b'I' => {
                    let line = self.line()?.trim().to_owned();
                    let o = match line.as_str() {
                        "00" => Obj::Bool(false),
                        "01" => Obj::Bool(true),
                        s => Obj::Int(s.parse().map_err(|_| self.err(format!("bad INT {s:?}")))?),
                    };
                    self.push(o);
                }
                b'L' => {
                    let line = self.line()?.trim().trim_end_matches('L').to_owned();
                    let v = line
                        .parse()
                        .map_err(|_| self.err(format!("bad or too large LONG {line:?}")))?;
                    self.push(Obj::Int(v));
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.le()?);
                    self.push(Obj::Float(v));
                }
                b'F' => {
                    let line = self.line()?.trim().to_owned();
                    let v = line
                        .parse()
                        .map_err(|_| self.err(format!("bad FLOAT {line:?}")))?;
                    self.push(Obj::Float(v));
                }
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        b'X' => self.len_u32()?,
                        0x8c => self.u8()? as usize,
                        _ => self.len_u64()?,
                    };
                    let r = self.take(n)?;
                    let s = self.string(r)?;
                    self.push(s);
                }
                b'B' | b'C' | 0x8e | 0x96 | b'T' | b'U' => {
                    // BINBYTES, SHORT_BINBYTES, BINBYTES8, BYTEARRAY8; BINSTRING and
                    // SHORT_BINSTRING (Python 2 str) are read as bytes.
                    let n = match op {
                        b'B' | b'T' => self.len_u32()?,
                        b'C' | b'U' => self.u8()? as usize,
                        _ => self.len_u64()?,
                    };
                    let r = self.take(n)?;
                    let b = self.bytes(r);
                    self.push(b);
                }
                0x97 => {
                    return Err(self.err(
                        "NEXT_BUFFER: out-of-band buffers are not supported \
                         (pickle the data in-band)",
                    ))
                }
                0x98 => {
                    // READONLY_BUFFER: only changes mutability.
                    self.top()?;
                }
                b']' => self.push(Obj::List(Vec::new())),
                b'}' => self.push(Obj::Dict(Vec::new())),
                b')' => self.push(Obj::Tuple(Vec::new())),
                0x8f => self.push(Obj::Set(Vec::new())),
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    self.push(Obj::Tuple(items));
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Obj::Tuple(items));
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Obj::List(items));
                }
                0x91 => {
                    let items = self.pop_mark()?;
                    self.push(Obj::Set(items));
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    let pairs = pairs(&items)
                        .ok_or_else(|| self.err("DICT with an odd number of items"))?;
                    self.push(Obj::Dict(pairs));
                }
                b'a' => {
                    let v = self.pop()?;
                    let l = self.top()?;
                    self.extend_list(l, vec![v])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    let l = self.top()?;
                    self.extend_list(l, items)?;
                }
                0x90 => {
                    let items = self.pop_mark()?;
                    let s = self.top()?;
                    match &mut self.arena[s] {
                        Obj::Set(v) => v.extend(items),
                        _ => return Err(self.err("ADDITEMS on something that is not a set")),
                    }
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let d = self.top()?;
                    self.extend_dict(d, vec![(k, v)])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let p = pairs(&items)
                        .ok_or_else(|| self.err("SETITEMS with an odd number of items"))?;
                    let d = self.top()?;
                    self.extend_dict(d, p)?;
                }
                b'q' => {
                    let k = self.u8()?;
                    self.memo_put(k.into())?;
                }
                b'r' => {
                    let k = u32::from_le_bytes(self.le()?);
                    self.memo_put(k.into())?;
                }
                b'p' => {
                    let line = self.line()?.trim().to_owned();
                    let k = line
                        .parse()
                        .map_err(|_| self.err(format!("bad PUT {line:?}")))?;
                    self.memo_put(k)?;
                }
                0x94 => {
                    let k = self.memo.len() as u64;
                    self.memo_put(k)?;
                }
                b'h' => {
                    let k = self.u8()?;
                    self.memo_get(k.into())?;
                }
                b'j' => {
                    let k = u32::from_le_bytes(self.le()?);
                    self.memo_get(k.into())?;
                }
                b'g' => {
                    let line = self.line()?.trim().to_owned();
                    let k = line
                        .parse()
                        .map_err(|_| self.err(format!("bad GET {line:?}")))?;
                    self.memo_get(k)?;
                }
                b'c' => {
                    let module = self.line()?.to_owned();
                    let name = self.line()?.to_owned();
                    self.global(&module, &name)?;
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Obj::Str(m), Obj::Str(n)) =
                        (self.arena[module].clone(), self.arena[name].clone())
                    else {
                        return Err(self.err("STACK_GLOBAL needs two strings"));
                    };
                    self.global(&m, &n)?;
                }
                b'R' => {
                    let args = self.pop()?;
                    let f = self.pop()?;
                    let o = self.reduce(f, args)?;
                    self.push(o);
                }
                b'b' => {
                    let state = self.pop()?;
                    let obj = self.top()?;
                    self.build(obj, state)?;
                }
                0x81 | 0x92 => {
                    return Err(self.err("NEWOBJ: instances of Python classes are not supported"))
                }
                b'i' | b'o' => {
                    return Err(self.err("INST/OBJ: instances of Python classes are not supported"))
                }
                b'P' | b'Q' => return Err(self.err("persistent ids are not supported")),
                0x82..=0x84 => return Err(self.err("extension registry codes are not supported")),
                b'S' | b'V' => return Err(self.err("protocol 0 string opcodes are not supported")),
                other => return Err(self.err(format!("unknown opcode 0x{other:02x}"))),
            }
        }
    }

    fn extend_list(&mut self, l: Id, items: Vec<Id>) -> Result<()> {
        match &mut self.arena[l] {
            Obj::List(v) => {
                v.extend(items);
                Ok(())
            }
            _ => Err(self.err("APPEND on something that is not a list")),
        }
    }

    fn extend_dict(&mut self, d: Id, items: Vec<(Id, Id)>) -> Result<()> {
        match &mut self.arena[d] {
            Obj::Dict(v) => {
                v.extend(items);
                Ok(())
            }
            _ => Err(self.err("SETITEM on something that is not a dict")),
        }
    }

    fn global(&mut self, module: &str, name: &str) -> Result<()> {
        let g = Global::lookup(module, name).ok_or_else(|| {
            self.err(format!(
                "global `{module}.{name}` is not one this reader supports"
            ))
        })?;
        self.push(Obj::Global(g));
        Ok(())
    }

    fn tuple_items(&self, id: Id, what: &str) -> Result<Vec<Id>> {
        match &self.arena[id] {
            Obj::Tuple(v) | Obj::List(v) => Ok(v.clone()),
            _ => Err(self.err(format!("{what}: a tuple was expected"))),
        }
    }

    fn shape(&self, id: Id) -> Result<Vec<usize>> {
        let items = self.tuple_items(id, "array shape")?;
        let mut shape = Vec::with_capacity(items.len());
        for i in items {
            match self.arena[i] {
                Obj::Int(d) if d >= 0 => shape.push(d as usize),
                _ => return Err(self.err("array shape: non-negative ints expected")),
            }
        }
        if shape.len() > 32 {
            return Err(self.err("array shape: more than 32 dimensions"));
        }
        Ok(shape)
    }

    fn dtype(&self, id: Id) -> Result<Dtype> {
        match &self.arena[id] {
            Obj::Dtype(d) => Ok(d.clone()),
            _ => Err(self.err("a numpy dtype was expected")),
        }
    }

    fn bytes_of(&self, id: Id, what: &str) -> Result<Bytes> {
        match &self.arena[id] {
            Obj::Bytes(b) => Ok(b.clone()),
            _ => Err(self.err(format!("{what}: bytes were expected"))),
        }
    }

    /// Checks that `n` elements of `dtype` fill `data` exactly.
    fn check_size(&self, dtype: &Dtype, shape: &[usize], data: &ArrArg) -> Result<()> {
        let n = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or_else(|| self.err("array shape overflows"))?;
        match data {
            ArrArg::Raw(b) => {
                let want = n.checked_mul(dtype.itemsize);
                if dtype.kind == 'O' {
                    return Err(self.err("object array with raw data"));
                }
                if want != Some(b.len()) {
                    return Err(self.err(format!(
                        "array of shape {shape:?} and dtype {} needs {} bytes, the pickle holds {}",
                        dtype.descr(),
                        want.map_or_else(|| "too many".to_string(), |w| w.to_string()),
                        b.len()
                    )));
                }
            }
            ArrArg::Objects(v) => {
                if v.len() != n {
                    return Err(self.err(format!(
                        "object array of shape {shape:?} holds {} items",
                        v.len()
                    )));
                }
            }
        }
        Ok(())
    }

    fn reduce(&self, f: Id, args: Id) -> Result<Obj> {
        let Obj::Global(g) = self.arena[f] else {
            return Err(self.err("REDUCE on something that is not a supported callable"));
        };
        let a = self.tuple_items(args, "REDUCE arguments")?;
        let arg = |i: usize| -> Result<Id> {
            a.get(i)
                .copied()
                .ok_or_else(|| self.err(format!("{g:?}: too few arguments")))
        };
        Ok(match g {
            Global::Reconstruct => {
                let cls = arg(0)?;
                if !matches!(self.arena[cls], Obj::Global(Global::Ndarray)) {
                    return Err(self.err("_reconstruct of something other than numpy.ndarray"));
                }
                Obj::PendingArray
            }
            Global::FromBuffer => {
                let buf = self.bytes_of(arg(0)?, "_frombuffer buffer")?;
                let dtype = self.dtype(arg(1)?)?;
                let shape = self.shape(arg(2)?)?;
                let fortran = match &self.arena[arg(3)?] {
                    Obj::Str(s) if s == "C" => false,
                    Obj::Str(s) if s == "F" => true,
                    _ => return Err(self.err("_frombuffer order must be 'C' or 'F'")),
                };
                let data = ArrArg::Raw(buf);
                self.check_size(&dtype, &shape, &data)?;
                Obj::Array {
                    dtype,
                    shape,
                    fortran,
                    data,
                }
            }
            Global::Scalar => {
                let dtype = self.dtype(arg(0)?)?;
                let data = match a.get(1) {
                    Some(&b) => match &self.arena[b] {
                        Obj::Bytes(b) => ArrArg::Raw(b.clone()),
                        _ => ArrArg::Objects(vec![b]),
                    },
                    None => return Err(self.err("numpy scalar without data")),
                };
                if dtype.kind != 'O' {
                    self.check_size(&dtype, &[], &data)?;
                }
                Obj::Array {
                    dtype,
                    shape: Vec::new(),
                    fortran: false,
                    data,
                }
            }
            Global::Dtype => {
                let Obj::Str(s) = &self.arena[arg(0)?] else {
                    return Err(self.err("numpy.dtype: a type string was expected"));
                };
                let d = Dtype::parse(s)
                    .ok_or_else(|| self.err(format!("numpy.dtype: unsupported type {s:?}")))?;
                Obj::Dtype(d)
            }
            Global::CodecsEncode => {
                // _codecs.encode(str, 'latin1'): protocol 2's way to write bytes.
                let (Obj::Str(s), Some(Obj::Str(enc))) =
                    (&self.arena[arg(0)?], a.get(1).map(|&i| &self.arena[i]))
                else {
                    return Err(self.err("_codecs.encode: (str, encoding) expected"));
                };
                if enc != "latin1" && enc != "latin-1" {
                    return Err(self.err(format!("_codecs.encode: unsupported encoding {enc:?}")));
                }
                let mut out = Vec::with_capacity(s.len());
                for c in s.chars() {
                    let c = u32::from(c);
                    if c > 255 {
                        return Err(self.err("_codecs.encode: character outside latin-1"));
                    }
                    out.push(c as u8);
                }
                Obj::Bytes(Bytes::owned(out))
            }
            Global::BytesType | Global::ByteArrayType => match a.first() {
                None => Obj::Bytes(Bytes::owned(Vec::new())),
                Some(&b) => match &self.arena[b] {
                    Obj::Bytes(b) => Obj::Bytes(b.clone()),
                    _ => return Err(self.err("bytes()/bytearray(): bytes argument expected")),
                },
            },
            Global::OrderedDict => Obj::Dict(Vec::new()),
            Global::Ndarray => {
                return Err(self.err("calling numpy.ndarray directly is not supported"))
            }
        })
    }

    fn build(&mut self, obj: Id, state: Id) -> Result<()> {
        match self.arena[obj].clone() {
            Obj::PendingArray => {
                let mut s = self.tuple_items(state, "array state")?;
                if s.len() == 5 {
                    s.remove(0); // version
                }
                let [shape, dtype, fortran, raw] = s[..] else {
                    return Err(
                        self.err("array state: (version, shape, dtype, fortran, data) expected")
                    );
                };
                let shape = self.shape(shape)?;
                let dtype = self.dtype(dtype)?;
                let fortran = match self.arena[fortran] {
                    Obj::Bool(b) => b,
                    Obj::Int(i) => i != 0,
                    _ => return Err(self.err("array state: fortran flag must be a bool")),
                };
                let data = match &self.arena[raw] {
                    Obj::Bytes(b) => ArrArg::Raw(b.clone()),
                    Obj::List(v) if dtype.kind == 'O' => ArrArg::Objects(v.clone()),
                    _ => {
                        return Err(self
                            .err("array state: data must be bytes (or a list for dtype=object)"))
                    }
                };
                self.check_size(&dtype, &shape, &data)?;
                self.arena[obj] = Obj::Array {
                    dtype,
                    shape,
                    fortran,
                    data,
                };
                Ok(())
            }
            Obj::Dtype(mut d) => {
                // (version, byteorder, subarray, names, fields, elsize, alignment, flags[, meta])
                let s = self.tuple_items(state, "dtype state")?;
                if s.len() < 5 {
                    return Err(self.err("dtype state: too short"));
                }
                match &self.arena[s[1]] {
                    Obj::Str(e) if e == "<" || e == "=" => d.endian = Endian::Little,
                    Obj::Str(e) if e == ">" => d.endian = Endian::Big,
                    Obj::Str(e) if e == "|" => d.endian = Endian::NotApplicable,
                    _ => return Err(self.err("dtype state: bad byte order")),
                }
                if !matches!(self.arena[s[2]], Obj::None) || !matches!(self.arena[s[3]], Obj::None)
                {
                    return Err(self.err(format!(
                        "structured or sub-array dtype {} is not supported",
                        d.descr()
                    )));
                }
                if let Some(&es) = s.get(5) {
                    if let Obj::Int(n) = self.arena[es] {
                        if n > 0 && matches!(d.kind, 'S' | 'U' | 'V') {
                            d.itemsize = n as usize;
                        }
                    }
                }
                self.arena[obj] = Obj::Dtype(d);
                Ok(())
            }
            Obj::Dict(_) => {
                // dict.__setstate__-free BUILD: a dict of attributes, merged.
                match self.arena[state].clone() {
                    Obj::Dict(items) => self.extend_dict(obj, items),
                    _ => Err(self.err("BUILD on a dict with a state that is not a dict")),
                }
            }
            _ => Err(self.err("BUILD on an object that has no supported state")),
        }
    }

    fn resolve(&self, id: Id, depth: usize, budget: &mut usize) -> Result<Value> {
        if depth > MAX_DEPTH {
            return Err(self.err("nesting too deep (or a self-referencing object)"));
        }
        *budget = budget
            .checked_sub(1)
            .ok_or_else(|| self.err("too many shared references"))?;
        let list = |v: &[Id], budget: &mut usize| -> Result<Vec<Value>> {
            v.iter()
                .map(|&i| self.resolve(i, depth + 1, budget))
                .collect()
        };
        Ok(match &self.arena[id] {
            Obj::None => Value::None,
            Obj::Bool(b) => Value::Bool(*b),
            Obj::Int(i) => Value::Int(*i),
            Obj::Float(f) => Value::Float(*f),
            Obj::Str(s) => Value::Str(s.clone()),
            Obj::Bytes(b) => Value::Bytes(b.clone()),
            Obj::List(v) => Value::List(list(v, budget)?),
            Obj::Tuple(v) => Value::Tuple(list(v, budget)?),
            Obj::Set(v) => Value::Set(list(v, budget)?),
            Obj::Dict(v) => {
                let mut out = Vec::with_capacity(v.len());
                for &(k, x) in v {
                    out.push((
                        self.resolve(k, depth + 1, budget)?,
                        self.resolve(x, depth + 1, budget)?,
                    ));
                }
                Value::Dict(out)
            }
            Obj::Array {
                dtype,
                shape,
                fortran,
                data,
            } => Value::Array(NdArray {
                dtype: dtype.clone(),
                shape: shape.clone(),
                fortran: *fortran,
                data: match data {
                    ArrArg::Raw(b) => ArrayData::Raw(b.clone()),
                    ArrArg::Objects(v) => ArrayData::Objects(list(v, budget)?),
                },
            }),
            Obj::Global(g) => {
                return Err(self.err(format!("a bare reference to {g:?} in the data")))
            }
            Obj::Dtype(d) => {
                return Err(self.err(format!("a bare numpy dtype {} in the data", d.descr())))
            }
            Obj::PendingArray => return Err(self.err("a numpy array without its BUILD state")),
        })
    }
}

fn pairs(items: &[Id]) -> Option<Vec<(Id, Id)>> {
    if items.len() & 1 == 1 {
        return None;
    }
    Some(items.chunks_exact(2).map(|c| (c[0], c[1])).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(bytes: &[u8]) -> Result<Value> {
        parse(&Bytes::owned(bytes.to_vec()), Path::new("test.pkl"))
    }

    fn ok(bytes: &[u8]) -> Value {
        p(bytes).unwrap_or_else(|e| panic!("{e}"))
    }

    fn err(bytes: &[u8]) -> String {
        match p(bytes) {
            Err(e @ Error::Format { .. }) => {
                let s = e.to_string();
                assert!(s.starts_with("test.pkl: pickle: "), "{s}");
                s
            }
            Err(e) => panic!("wrong error kind {e:?}"),
            Ok(v) => panic!("expected an error, got {v:?}"),
        }
    }

    fn ints(v: &Value) -> Vec<i64> {
        match v {
            Value::List(x) | Value::Tuple(x) => x
                .iter()
                .map(|i| match i {
                    Value::Int(i) => *i,
                    other => panic!("{other:?}"),
                })
                .collect(),
            other => panic!("{other:?}"),
        }
    }

    /// A short str opcode.
    fn s(text: &str) -> Vec<u8> {
        let mut v = vec![0x8c, text.len() as u8];
        v.extend_from_slice(text.as_bytes());
        v
    }

    const DICT: &[u8] =
        b"\x80\x02}q\x00(X\x01\x00\x00\x00aK\x01X\x01\x00\x00\x00b]q\x01(K\x02K\x03eu.";

    #[test]
    fn dict_list_ints() {
        let v = ok(DICT);
        assert!(matches!(v.get("a"), Some(Value::Int(1))));
        assert_eq!(ints(v.get("b").unwrap()), [2, 3]);
        assert!(v.get("c").is_none());
    }

    #[test]
    fn scalars() {
        // BININT -2, BININT2 513, LONG1 -1, LONG1 (empty) 0, LONG1 2^40, LONG4 5
        let v = ok(b"\x80\x02(J\xfe\xff\xff\xffM\x01\x02\x8a\x01\xff\x8a\x00\x8a\x06\x00\x00\x00\x00\x00\x01\x8b\x01\x00\x00\x00\x05t.");
        assert_eq!(ints(&v), [-2, 513, -1, 0, 1 << 40, 5]);
        let v = ok(b"\x80\x02G?\xf8\x00\x00\x00\x00\x00\x00\x88\x89\x87.");
        let Value::Tuple(t) = v else { panic!() };
        assert!(
            matches!(t[..], [Value::Float(f), Value::Bool(true), Value::Bool(false)] if f == 1.5)
        );
        assert!(matches!(ok(b"\x80\x02N."), Value::None));
        assert!(matches!(ok(b"\x80\x02)."), Value::Tuple(ref t) if t.is_empty()));
        assert!(
            err(b"\x80\x02\x8a\x09\x00\x00\x00\x00\x00\x00\x00\x00\x01.").contains("too large")
        );
        // Text INT, FLOAT (protocol 0 style).
        let v = ok(b"(I42\nI01\nF0.25\nt.");
        let Value::Tuple(t) = v else { panic!() };
        assert!(matches!(t[..], [Value::Int(42), Value::Bool(true), Value::Float(f)] if f == 0.25));
    }

    #[test]
    fn strings_and_bytes() {
        let mut b = b"\x80\x04(".to_vec();
        b.extend(s("héllo"));
        b.extend(b"C\x03abcB\x02\x00\x00\x00xy\x8e\x01\x00\x00\x00\x00\x00\x00\x00z");
        b.extend(
            b"\x96\x02\x00\x00\x00\x00\x00\x00\x00\x01\x02\x8d\x01\x00\x00\x00\x00\x00\x00\x00qt.",
        );
        let Value::Tuple(t) = ok(&b) else { panic!() };
        assert_eq!(t[0].as_str(), Some("héllo"));
        let bytes: Vec<Vec<u8>> = t[1..5]
            .iter()
            .map(|v| match v {
                Value::Bytes(b) => b.to_vec(),
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(
            bytes,
            [b"abc".to_vec(), b"xy".to_vec(), b"z".to_vec(), vec![1, 2]]
        );
        assert_eq!(t[5].as_str(), Some("q"));
        assert!(err(b"\x80\x04\x8c\x02\xff\xfe.").contains("UTF-8"));
        // Protocol 2 writes bytes as _codecs.encode(str, 'latin1').
        let v = ok(
            b"\x80\x02c_codecs\nencode\nX\x03\x00\x00\x00\xc3\xbfaX\x06\x00\x00\x00latin1\x86R.",
        );
        assert!(matches!(v, Value::Bytes(ref b) if b[..] == [0xff, b'a']));
        let v = ok(b"\x80\x02c__builtin__\nbytes\n)R.");
        assert!(matches!(v, Value::Bytes(ref b) if b.is_empty()));
    }

    #[test]
    fn memo_shares_mutated_objects() {
        // EMPTY_LIST MEMOIZE MARK 1 APPENDS BINGET 0 TUPLE2: the list is shared, filled.
        let Value::Tuple(t) = ok(b"\x80\x04]\x94(K\x01eh\x00\x86.") else {
            panic!()
        };
        assert_eq!(ints(&t[0]), [1]);
        assert_eq!(ints(&t[1]), [1]);
        // LONG_BINPUT / LONG_BINGET, text PUT / GET.
        let v = ok(b"\x80\x02K\x07r\x10\x00\x01\x00j\x10\x00\x01\x00\x86.");
        assert_eq!(ints(&v), [7, 7]);
        let v = ok(b"K\x05p3\ng3\n\x86.");
        assert_eq!(ints(&v), [5, 5]);
        assert!(err(b"\x80\x02h\x05.").contains("memo key 5"));
    }

    #[test]
    fn frames_sets_and_stack_ops() {
        let mut b = b"\x80\x04\x95\x0b\x00\x00\x00\x00\x00\x00\x00".to_vec();
        b.extend(b"\x8f(K\x01K\x02\x90K\x09\x30\x32\x86.");
        let Value::Tuple(t) = ok(&b) else { panic!() };
        assert!(matches!(&t[0], Value::Set(x) if x.len() == 2));
        assert!(matches!(&t[1], Value::Set(x) if x.len() == 2));
        assert!(err(b"\x80\x04\x95\xff\x00\x00\x00\x00\x00\x00\x00N.").contains("frame"));
        // POP_MARK drops everything above the mark; a MARK is popped by POP.
        assert_eq!(ints(&ok(b"K\x01(K\x02K\x031(0K\x04\x86.")), [1, 4]);
        // dict from MARK ... DICT, SETITEM.
        let v = ok(b"\x80\x02(X\x01\x00\x00\x00kK\x01dX\x01\x00\x00\x00jK\x02s.");
        assert!(matches!(v.get("k"), Some(Value::Int(1))));
        assert!(matches!(v.get("j"), Some(Value::Int(2))));
    }

    #[test]
    fn malformed_stacks() {
        assert!(err(b"\x80\x02a.").contains("underflow"));
        assert!(err(b"\x80\x02.").contains("underflow"));
        assert!(err(b"\x80\x021.").contains("MARK"));
        assert!(err(b"\x80\x02K\x01K\x02a.").contains("not a list"));
        assert!(err(b"\x80\x02}(K\x01u.").contains("odd"));
        assert!(err(b"\x80\x06N.").contains("protocol 6"));
        assert!(err(b"\x80\x02\xff").contains("unknown opcode 0xff"));
        assert!(err(b"\x80\x05\x97.").contains("out-of-band"));
        assert!(err(b"\x80\x02N").contains("truncated"));
        assert!(err(b"\x80\x02B\xff\xff\xff\x7fabc.").contains("truncated"));
        assert!(err(b"\x80\x04\x8e\xff\xff\xff\xff\xff\xff\xff\xff.").contains("b"));
    }

    #[test]
    fn unknown_globals_are_named() {
        let e = err(b"\x80\x02cos\nsystem\nX\x02\x00\x00\x00ls\x85R.");
        assert!(e.contains("`os.system`"), "{e}");
        let mut b = b"\x80\x04".to_vec();
        b.extend(s("subprocess"));
        b.extend(s("run"));
        b.extend(b"\x93.");
        assert!(err(&b).contains("`subprocess.run`"));
        // A bare known global in the data.
        assert!(err(b"\x80\x02cnumpy\nndarray\n.").contains("bare reference"));
    }

    #[test]
    fn deep_nesting_and_shared_reference_bombs_are_errors() {
        let mut b = b"\x80\x02".to_vec();
        b.extend(std::iter::repeat_n(b']', 300));
        b.extend(std::iter::repeat_n(b'a', 299));
        b.push(b'.');
        assert!(err(&b).contains("too deep"));
        // (x, x) doubled 60 times: 2^60 nodes if resolved naively.
        let mut b = b"\x80\x02]".to_vec();
        for _ in 0..60 {
            b.extend(b"2\x86");
        }
        b.push(b'.');
        assert!(err(&b).contains("shared references"));
    }

    #[test]
    fn object_count_is_bounded() {
        let mut b = b"\x80\x02N".to_vec();
        b.extend(std::iter::repeat_n(b'2', MAX_OBJECTS + 2));
        b.push(b'.');
        assert!(err(&b).contains("objects"));
    }

    /// `_reconstruct` + BUILD of a (2, 3) float32 array, hand-assembled as numpy does it.
    fn array_pickle(module: &str, fortran: bool, raw: &[u8], descr: &str) -> Vec<u8> {
        let mut b = b"\x80\x03c".to_vec();
        b.extend(format!("{module}\n_reconstruct\n").as_bytes());
        b.extend(b"cnumpy\nndarray\nK\x00\x85C\x01b\x87R");
        b.extend(b"(K\x01K\x02K\x03\x86cnumpy\ndtype\n");
        b.push(0x8c);
        b.push(descr.len() as u8);
        b.extend(descr.as_bytes());
        b.extend(
            b"\x89\x88\x87R(K\x03X\x01\x00\x00\x00<NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb",
        );
        b.push(if fortran { 0x88 } else { 0x89 });
        b.push(b'C');
        b.push(raw.len() as u8);
        b.extend(raw);
        b.extend(b"tb.");
        b
    }

    #[test]
    fn numpy_arrays() {
        let vals: Vec<f32> = (0..6).map(|i| i as f32 * 0.5).collect();
        let raw: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        for module in ["numpy.core.multiarray", "numpy._core.multiarray"] {
            let v = ok(&array_pickle(module, false, &raw, "f4"));
            let a = v.as_array().unwrap();
            assert_eq!(a.shape, [2, 3]);
            assert_eq!(a.dtype.descr(), "<f4");
            let path = Path::new("t");
            assert_eq!(a.to_f32(path, "x").unwrap(), vals);
            assert_eq!(a.to_bool(path, "x").unwrap()[..2], [false, true]);
            assert!(a.byte_strings(path, "x").is_err());
        }
        // Fortran order: storage [a00 a10 a01 a11 a02 a12].
        let v = ok(&array_pickle("numpy.core.multiarray", true, &raw, "f4"));
        let got = v.as_array().unwrap().to_f32(Path::new("t"), "x").unwrap();
        assert_eq!(got, [0.0, 1.0, 2.0, 0.5, 1.5, 2.5]);
        // Wrong data length, unsupported dtype.
        assert!(err(&array_pickle(
            "numpy.core.multiarray",
            false,
            &raw[..20],
            "f4"
        ))
        .contains("needs 24 bytes"));
        // A dtype we parse but cannot convert to numbers.
        let raw48 = [0u8; 48];
        let v = ok(&array_pickle("numpy.core.multiarray", false, &raw48, "c8"));
        let e = v
            .as_array()
            .unwrap()
            .to_f32(Path::new("t"), "x")
            .unwrap_err();
        assert!(e.to_string().contains("<c8"), "{e}");
        // Truncating the array pickle anywhere is an error, never a panic.
        let full = array_pickle("numpy.core.multiarray", false, &raw, "f4");
        for n in 0..full.len() {
            assert!(p(&full[..n]).is_err(), "cut at {n}");
        }
    }

    #[test]
    fn dtype_strings() {
        let d = Dtype::parse("<f4").unwrap();
        assert_eq!((d.kind, d.itemsize, d.endian), ('f', 4, Endian::Little));
        assert_eq!(Dtype::parse(">i8").unwrap().endian, Endian::Big);
        assert_eq!(Dtype::parse("b1").unwrap().descr(), "|b1");
        assert_eq!(Dtype::parse("u1").unwrap().descr(), "|u1");
        assert_eq!(Dtype::parse("S17").unwrap().descr(), "|S17");
        assert_eq!(Dtype::parse("O8").unwrap().descr(), "|O");
        assert_eq!(Dtype::parse("f2").unwrap().descr(), "<f2");
        assert!(Dtype::parse("").is_none());
        assert!(Dtype::parse("<").is_none());
        assert!(Dtype::parse("f").is_none());
        assert!(Dtype::parse("4f").is_none());
    }

    #[test]
    fn elements_of_every_numeric_dtype() {
        let path = Path::new("t");
        let arr = |descr: &str, raw: Vec<u8>, n: usize| NdArray {
            dtype: Dtype::parse(descr).unwrap(),
            shape: vec![n],
            fortran: false,
            data: ArrayData::Raw(Bytes::owned(raw)),
        };
        let f = |a: NdArray| a.to_f64(path, "x").unwrap();
        assert_eq!(f(arr("b1", vec![0, 1, 2], 3)), [0.0, 1.0, 1.0]);
        assert_eq!(f(arr("i1", vec![0xff], 1)), [-1.0]);
        assert_eq!(f(arr("<u2", vec![1, 2], 1)), [513.0]);
        assert_eq!(f(arr(">u2", vec![1, 2], 1)), [258.0]);
        assert_eq!(f(arr("<i2", (-3i16).to_le_bytes().to_vec(), 1)), [-3.0]);
        assert_eq!(f(arr("<i4", (-7i32).to_le_bytes().to_vec(), 1)), [-7.0]);
        assert_eq!(f(arr("<u4", 9u32.to_le_bytes().to_vec(), 1)), [9.0]);
        assert_eq!(f(arr("<i8", (-9i64).to_le_bytes().to_vec(), 1)), [-9.0]);
        assert_eq!(f(arr("<u8", 10u64.to_le_bytes().to_vec(), 1)), [10.0]);
        assert_eq!(
            f(arr(
                "<f2",
                half::f16::from_f32(0.5).to_le_bytes().to_vec(),
                1
            )),
            [0.5]
        );
        assert_eq!(f(arr(">f8", 2.25f64.to_be_bytes().to_vec(), 1)), [2.25]);
        assert!(arr("<f4", vec![0; 3], 1).to_f64(path, "x").is_err());
        let s = arr("S3", b"ab\0xyz".to_vec(), 2);
        let items = s.byte_strings(path, "x").unwrap();
        assert_eq!((&items[0][..], &items[1][..]), (&b"ab"[..], &b"xyz"[..]));
    }
}
