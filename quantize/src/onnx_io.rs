//! Reading and writing ONNX models with their external weight data, through tract's prost
//! types (`tract_onnx::pb`).

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use prost::Message;
use tract_onnx::pb::{tensor_proto::DataType, ModelProto, StringStringEntryProto, TensorProto};

use crate::{Error, Result};

/// Initialisers at least this large go to the external data file.
const EXTERNAL_MIN_BYTES: usize = 1024;
/// Alignment of each tensor in the external data file.
const EXTERNAL_ALIGN: u64 = 64;

/// Reads `path` and inlines every external initialiser (`raw_data` filled, external fields
/// cleared), and turns typed float/int32 fields into `raw_data`, so passes see one form.
pub fn load(path: &Path) -> Result<ModelProto> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let mut model = ModelProto::decode(bytes.as_slice())
        .map_err(|e| Error::format(path, format!("not an ONNX model: {e}")))?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let graph = model
        .graph
        .as_mut()
        .ok_or_else(|| Error::format(path, "the model has no graph"))?;
    let mut files: HashMap<PathBuf, Vec<u8>> = HashMap::new();
    for t in &mut graph.initializer {
        inline_tensor(t, dir, &mut files, path)?;
    }
    for n in &mut graph.node {
        for a in &mut n.attribute {
            if let Some(t) = a.t.as_mut() {
                inline_tensor(t, dir, &mut files, path)?;
            }
        }
    }
    Ok(model)
}

fn inline_tensor(
    t: &mut TensorProto,
    dir: &Path,
    files: &mut HashMap<PathBuf, Vec<u8>>,
    model_path: &Path,
) -> Result<()> {
    if t.data_location == Some(1) {
        let kv: HashMap<&str, &str> = t
            .external_data
            .iter()
            .map(|e| (e.key.as_str(), e.value.as_str()))
            .collect();
        let field = format!("initializer `{}` external_data", t.name);
        let loc = kv
            .get("location")
            .ok_or_else(|| Error::field(model_path, &field, "no `location`"))?;
        let file = dir.join(loc);
        if !files.contains_key(&file) {
            let data = std::fs::read(&file).map_err(|e| Error::io(&file, e))?;
            files.insert(file.clone(), data);
        }
        let data = &files[&file];
        let num = |k: &str| -> Result<Option<usize>> {
            kv.get(k)
                .map(|v| {
                    v.parse::<usize>().map_err(|_| {
                        Error::field(model_path, &field, format!("`{k}` = `{v}` is not a number"))
                    })
                })
                .transpose()
        };
        let offset = num("offset")?.unwrap_or(0);
        let length = num("length")?.unwrap_or(data.len().saturating_sub(offset));
        let end = offset
            .checked_add(length)
            .filter(|&e| e <= data.len())
            .ok_or_else(|| {
                Error::format(
                    &file,
                    format!(
                        "initializer `{}` wants bytes {offset}..{} of a {}-byte file",
                        t.name,
                        offset as u128 + length as u128,
                        data.len()
                    ),
                )
            })?;
        t.raw_data = data[offset..end].to_vec();
        t.external_data.clear();
        t.data_location = None;
    }
    if t.raw_data.is_empty() {
        if !t.float_data.is_empty() && t.data_type == DataType::Float as i32 {
            t.raw_data = t.float_data.iter().flat_map(|v| v.to_le_bytes()).collect();
            t.float_data.clear();
        } else if !t.int64_data.is_empty() && t.data_type == DataType::Int64 as i32 {
            t.raw_data = t.int64_data.iter().flat_map(|v| v.to_le_bytes()).collect();
            t.int64_data.clear();
        }
    }
    Ok(())
}

/// One external-data reference of an ONNX file (an initialiser or a tensor attribute).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ExternalRef {
    /// The tensor's name.
    pub tensor: String,
    /// Its `location`, as written (relative to the ONNX file's folder).
    pub location: String,
    /// Its `offset` (0 when absent).
    pub offset: u64,
    /// Its `length` (`None`: to the end of the file).
    pub length: Option<u64>,
}

/// Every external-data reference of the ONNX file `path`, without reading any weights (for
/// checking that a bundle's graphs only read files of the bundle). Malformed references (no
/// `location`, non-numeric `offset` / `length`) are errors naming the tensor.
pub fn external_refs(path: &Path) -> Result<Vec<ExternalRef>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    external_refs_in(path, &bytes)
}

/// [`external_refs`] of a graph's bytes already in memory (`path` names it in errors).
pub fn external_refs_in(path: &Path, bytes: &[u8]) -> Result<Vec<ExternalRef>> {
    let model = ModelProto::decode(bytes)
        .map_err(|e| Error::format(path, format!("not an ONNX model: {e}")))?;
    let graph = model
        .graph
        .as_ref()
        .ok_or_else(|| Error::format(path, "the model has no graph"))?;
    let tensors = graph.initializer.iter().chain(
        graph
            .node
            .iter()
            .flat_map(|n| n.attribute.iter().filter_map(|a| a.t.as_ref())),
    );
    let mut out = Vec::new();
    for t in tensors.filter(|t| t.data_location == Some(1)) {
        let field = format!("initializer `{}` external_data", t.name);
        let get = |k: &str| {
            t.external_data
                .iter()
                .find(|e| e.key == k)
                .map(|e| &e.value)
        };
        let num = |k: &str| -> Result<Option<u64>> {
            get(k)
                .map(|v| {
                    v.parse::<u64>().map_err(|_| {
                        Error::field(path, &field, format!("`{k}` = `{v}` is not a number"))
                    })
                })
                .transpose()
        };
        out.push(ExternalRef {
            tensor: t.name.clone(),
            location: get("location")
                .ok_or_else(|| Error::field(path, &field, "no `location`"))?
                .clone(),
            offset: num("offset")?.unwrap_or(0),
            length: num("length")?,
        });
    }
    Ok(out)
}

/// Writes `model` as `dir/<stem>.onnx`, initialisers of 1 KiB or more in
/// `dir/<stem>.onnx.data`. Returns the file names written. Refuses to overwrite.
pub fn save(model: &ModelProto, dir: &Path, stem: &str) -> Result<Vec<String>> {
    let onnx_name = format!("{stem}.onnx");
    let data_name = format!("{stem}.onnx.data");
    let onnx_path = dir.join(&onnx_name);
    let data_path = dir.join(&data_name);
    let mut model = model.clone();
    let graph = model
        .graph
        .as_mut()
        .ok_or_else(|| Error::format(&onnx_path, "the model has no graph"))?;
    let mut data: Vec<u8> = Vec::new();
    let attr_tensors = graph
        .node
        .iter_mut()
        .flat_map(|n| n.attribute.iter_mut().filter_map(|a| a.t.as_mut()));
    for t in graph.initializer.iter_mut().chain(attr_tensors) {
        if t.raw_data.len() < EXTERNAL_MIN_BYTES {
            continue;
        }
        let offset = (data.len() as u64).div_ceil(EXTERNAL_ALIGN) * EXTERNAL_ALIGN;
        data.resize(offset as usize, 0);
        data.extend_from_slice(&t.raw_data);
        let entry = |k: &str, v: String| StringStringEntryProto {
            key: k.into(),
            value: v,
        };
        t.external_data = vec![
            entry("location", data_name.clone()),
            entry("offset", offset.to_string()),
            entry("length", t.raw_data.len().to_string()),
        ];
        t.data_location = Some(1);
        t.raw_data = Vec::new();
    }
    let mut written = vec![onnx_name];
    write_new(&onnx_path, &model.encode_to_vec())?;
    if !data.is_empty() {
        write_new(&data_path, &data)?;
        written.push(data_name);
    }
    Ok(written)
}

/// Creates `path` with `bytes`; an existing file is an error, never overwritten.
pub fn write_new(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(|e| Error::io(path, e))?;
    f.write_all(bytes).map_err(|e| Error::io(path, e))
}

/// The f32 values of a FLOAT initialiser (after [`load`]).
pub fn f32_values(t: &TensorProto) -> Option<Vec<f32>> {
    if t.data_type != DataType::Float as i32 || !t.raw_data.len().is_multiple_of(4) {
        return None;
    }
    let v: Vec<f32> = t
        .raw_data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let n: i64 = t.dims.iter().product();
    (n as usize == v.len()).then_some(v)
}

/// A FLOAT initialiser.
pub fn f32_tensor(name: &str, dims: &[i64], v: &[f32]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: DataType::Float as i32,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

/// An INT8 initialiser.
pub fn i8_tensor(name: &str, dims: &[i64], v: &[i8]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: DataType::Int8 as i32,
        raw_data: v.iter().map(|x| *x as u8).collect(),
        ..Default::default()
    }
}

/// A FLOAT16 initialiser.
pub fn f16_tensor(name: &str, dims: &[i64], v: &[half::f16]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: DataType::Float16 as i32,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

/// An INT64 initialiser.
pub fn i64_tensor(name: &str, dims: &[i64], v: &[i64]) -> TensorProto {
    TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: DataType::Int64 as i32,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}
