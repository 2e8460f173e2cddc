//! Which code runs each int8 layer, chosen by measurement at load.
//!
//! After `qops::fuse_dynquant` / `fuse_rescale` every quantised MatMul of an int8 bundle is
//! `x -> DynQuant -> MatMulInteger (tract EinSum, i8 x i8 -> i32) -> Rescale`. Three codes
//! can run it, and which is fastest depends on the CPU:
//!
//! - [`Int8Kernel::Ours`]: [`Int8Linear`], one op: the same activation quantisation, our
//!   `vpmaddubsw` product ([`crate::runtime::kernels::i8gemm`], 7-bit weights) and the rescale fused;
//! - [`Int8Kernel::Tract`]: the graph as it is (tract's int8 kernels: fast with VNNI / AMX,
//!   `avx2_mmm_i32_8x8` without);
//! - [`Int8Kernel::F32`]: the layer in f32 on the dequantised weights `w8 * wscale` (our
//!   AVX-512 sgemm or tract's f32 kernels), no activation quantisation.
//!
//! [`swap_int8_layers`] times the three on each layer's shape (at most [`CALIB_ROWS`] rows,
//! best of a few runs, each candidate built and optimised as the graph would run it), takes
//! the fastest, and keeps the answer in a cache file per CPU
//! (`$POINTST3R_KERNEL_CACHE`, else `$XDG_CACHE_HOME/pointst3r/int8-kernels.json`, else
//! `~/.cache/pointst3r/int8-kernels.json`; `off` keeps it in memory only), keyed by the CPU's
//! model name and features, tract's version and this crate's. `POINTST3R_INT8_KERNEL`
//! (`ours`, `avx512bw`, `avx2`, `scalar`, `tract`, `f32`, or `measure`, the default) forces
//! one for every layer; [`crate::runtime::LoadOptions::int8_kernel`] does the same per load (tests).
//! What was chosen, and the timings behind it, is kept for `pointst3r info`
//! ([`int8_choices`]).

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

use super::qops::{DynQuant, Rescale};
use crate::runtime::kernels::i8gemm::{gemm_packed, quantize_pack, I8Isa, PackedI8};

/// The code that runs one int8 layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Int8Kernel {
    Ours(I8Isa),
    Tract,
    F32,
}

impl Int8Kernel {
    pub fn name(self) -> String {
        match self {
            Int8Kernel::Ours(isa) => format!("ours-{}", isa.name()),
            Int8Kernel::Tract => "tract-int8".into(),
            Int8Kernel::F32 => "f32-dequantised".into(),
        }
    }

    fn parse(s: &str) -> Option<Int8Kernel> {
        Some(match s {
            "ours-avx512vnni" => Int8Kernel::Ours(I8Isa::Avx512Vnni),
            "ours-avxvnni" => Int8Kernel::Ours(I8Isa::AvxVnni),
            "ours-avx512bw" => Int8Kernel::Ours(I8Isa::Avx512bw),
            "ours-avx2" => Int8Kernel::Ours(I8Isa::Avx2),
            "ours-scalar" => Int8Kernel::Ours(I8Isa::Scalar),
            "tract-int8" => Int8Kernel::Tract,
            "f32-dequantised" => Int8Kernel::F32,
            _ => return None,
        })
    }
}

/// How the kernel of each int8 layer is decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Int8Policy {
    /// `POINTST3R_INT8_KERNEL`, else [`Int8Policy::Measure`].
    #[default]
    FromEnv,
    /// Time the candidates (or read the cache).
    Measure,
    /// This kernel for every layer.
    Force(Int8Kernel),
}

impl Int8Policy {
    /// Parses a `POINTST3R_INT8_KERNEL` value.
    pub fn parse(s: &str) -> Result<Int8Policy, String> {
        Ok(match s {
            "" | "measure" => Int8Policy::Measure,
            "ours" => Int8Policy::Force(Int8Kernel::Ours(I8Isa::detect())),
            "avx512vnni" => Int8Policy::Force(Int8Kernel::Ours(I8Isa::Avx512Vnni)),
            "avxvnni" => Int8Policy::Force(Int8Kernel::Ours(I8Isa::AvxVnni)),
            "avx512bw" => Int8Policy::Force(Int8Kernel::Ours(I8Isa::Avx512bw)),
            "avx2" => Int8Policy::Force(Int8Kernel::Ours(I8Isa::Avx2)),
            "scalar" => Int8Policy::Force(Int8Kernel::Ours(I8Isa::Scalar)),
            "tract" => Int8Policy::Force(Int8Kernel::Tract),
            "f32" => Int8Policy::Force(Int8Kernel::F32),
            other => {
                return Err(format!(
                    "POINTST3R_INT8_KERNEL={other:?}: expected measure, ours, avx512vnni, avxvnni, \
                     avx512bw, avx2, scalar, tract or f32"
                ))
            }
        })
    }

    fn resolve(self) -> TractResult<Int8Policy> {
        let p = match self {
            Int8Policy::FromEnv => match std::env::var("POINTST3R_INT8_KERNEL") {
                Ok(v) => Int8Policy::parse(&v).map_err(|e| anyhow::anyhow!(e))?,
                Err(_) => Int8Policy::Measure,
            },
            p => p,
        };
        if let Int8Policy::Force(Int8Kernel::Ours(isa)) = p {
            ensure!(
                isa.available(),
                "int8 kernel {} forced, but this CPU lacks {}",
                Int8Kernel::Ours(isa).name(),
                isa.name()
            );
        }
        Ok(p)
    }
}

/// One layer's decision, for `pointst3r info`.
#[derive(Debug, Clone)]
pub struct Int8Choice {
    /// The layer's node prefix in the graph.
    pub layer: String,
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub kernel: Int8Kernel,
    /// `measured`, `cached` or `forced`, with the timings when measured.
    pub why: String,
}

static CHOICES: Mutex<Vec<Int8Choice>> = Mutex::new(Vec::new());

/// Every int8 layer's kernel decided in this process so far, in load order.
pub fn int8_choices() -> Vec<Int8Choice> {
    CHOICES.lock().map(|c| c.clone()).unwrap_or_default()
}

/// A quantised linear layer in one op: `DynQuant`'s quantisation of `x [.., k]`, the
/// `u8 x s8` product against the packed 7-bit weights and the fused rescale (+ bias).
#[derive(Debug, Clone)]
pub struct Int8Linear {
    pub per_token: bool,
    pub w: Arc<PackedI8>,
}

impl PartialEq for Int8Linear {
    fn eq(&self, other: &Self) -> bool {
        self.per_token == other.per_token && Arc::ptr_eq(&self.w, &other.w)
    }
}
impl Eq for Int8Linear {}

impl std::hash::Hash for Int8Linear {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        self.per_token.hash(state);
        (Arc::as_ptr(&self.w) as usize).hash(state);
    }
}

thread_local! {
    /// Per-thread buffers: the quantised, packed activation rows and their scales.
    static SCRATCH: std::cell::RefCell<(Vec<u8>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

impl Int8Linear {
    /// `y [m, n]` for `x [m, k]`.
    pub fn compute(&self, x: &[f32], y: &mut [f32]) {
        let k = self.w.k;
        let m = x.len() / k.max(1);
        SCRATCH.with(|s| {
            let mut s = s.borrow_mut();
            let (packed, scales) = &mut *s;
            quantize_pack(self.w.isa, x, m, k, self.per_token, scales, packed);
            gemm_packed(packed, m, &self.w, scales, y);
        })
    }
}

impl Op for Int8Linear {
    fn name(&self) -> StaticName {
        "pointst3r.Int8Linear".into()
    }
    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "k: {} n: {} kernel: {} per_token: {} bias: {}",
            self.w.k,
            self.w.n,
            self.w.isa.name(),
            self.per_token,
            self.w.has_bias()
        )])
    }
    op_as_typed_op!();
}

impl EvalOp for Int8Linear {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let x = &inputs[0];
        let mut shape = x.shape().to_vec();
        ensure!(
            shape.last() == Some(&self.w.k),
            "Int8Linear: input {shape:?}, weights for k = {}",
            self.w.k
        );
        *shape.last_mut().unwrap() = self.w.n;
        let xs = x
            .try_as_plain_ram()
            .context("Int8Linear input: not in plain memory")?;
        let xs = xs.as_slice::<f32>()?;
        let mut y = Tensor::zero::<f32>(&shape)?;
        {
            let mut yv = y.try_as_plain_ram_mut()?;
            self.compute(xs, yv.as_slice_mut::<f32>()?);
        }
        Ok(tvec!(y.into_tvalue()))
    }
}

impl TypedOp for Int8Linear {
    as_op!();

    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let x = inputs[0];
        ensure!(
            x.datum_type == f32::datum_type() && x.rank() >= 1,
            "Int8Linear wants f32"
        );
        let mut dims: Vec<TDim> = x.shape.iter().cloned().collect();
        *dims.last_mut().unwrap() = self.w.n.into();
        Ok(tvec!(f32::fact(dims)))
    }

    fn cost(&self, inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let rows: TDim = inputs[0].shape.iter().rev().skip(1).product();
        Ok(tvec!((
            Cost::FMA(i8::datum_type()),
            rows * (self.w.k * self.w.n)
        )))
    }
}

/// One quantised layer found in the graph.
struct Layer {
    prefix: String,
    /// The f32 activations DynQuant reads.
    x: OutletId,
    /// What the layer's output replaces (the Rescale node).
    out: OutletId,
    per_token: bool,
    /// The `[.., m, k]` input shape.
    x_shape: Vec<usize>,
    k: usize,
    /// Columns kept (the weight may carry padding columns past it).
    n: usize,
    /// The int8 weight `[k, ldw]` and its width.
    w8: Arc<Tensor>,
    ldw: usize,
    ws: Arc<Tensor>,
    bias: Option<Arc<Tensor>>,
    /// The nodes that compute it today, for the tract candidate: (dynquant op, einsum op and
    /// its constant inputs, rescale op).
    einsum: EinSum,
    einsum_consts: Vec<Arc<Tensor>>,
    rescale: Rescale,
}

impl Layer {
    fn m(&self) -> usize {
        self.x_shape[..self.x_shape.len() - 1].iter().product()
    }

    fn f32_weights(&self) -> TractResult<(Tensor, Option<Tensor>)> {
        let w8 = slice::<i8>(&self.w8)?;
        let ws = slice::<f32>(&self.ws)?;
        let mut w = vec![0f32; self.k * self.n];
        for kk in 0..self.k {
            for j in 0..self.n {
                w[kk * self.n + j] = f32::from(w8[kk * self.ldw + j]) * ws[j];
            }
        }
        let w = tensor1(&w).into_shape(&[self.k, self.n])?;
        let bias = match &self.bias {
            Some(b) => {
                let mut shape = vec![1; self.x_shape.len() - 1];
                shape.push(self.n);
                Some(b.as_ref().clone().into_shape(&shape)?)
            }
            None => None,
        };
        Ok((w, bias))
    }

    fn packed(&self, isa: I8Isa) -> TractResult<PackedI8> {
        let bias = match &self.bias {
            Some(b) => Some(slice::<f32>(b)?),
            None => None,
        };
        Ok(PackedI8::new(
            isa,
            slice::<i8>(&self.w8)?,
            (self.k, self.ldw, self.n),
            slice::<f32>(&self.ws)?,
            bias,
        ))
    }

    /// Wires `kernel`'s computation of this layer on `x` into `target`.
    fn wire(
        &self,
        target: &mut TypedModel,
        x: OutletId,
        kernel: Int8Kernel,
        packed: Option<Arc<PackedI8>>,
    ) -> TractResult<OutletId> {
        let t = |s: &str| format!("{}.q.{s}", self.prefix);
        match kernel {
            Int8Kernel::Ours(isa) => {
                let w = match packed {
                    Some(w) => w,
                    None => Arc::new(self.packed(isa)?),
                };
                let op = Int8Linear {
                    per_token: self.per_token,
                    w,
                };
                Ok(target.wire_node(t("int8linear"), op, &[x])?[0])
            }
            Int8Kernel::Tract => {
                let dq = target.wire_node(
                    t("dynquant"),
                    DynQuant {
                        per_token: self.per_token,
                    },
                    &[x],
                )?;
                let mut ins = vec![dq[0]];
                for (i, c) in self.einsum_consts.iter().enumerate() {
                    ins.push(target.add_const(t(&format!("acc.in{}", i + 1)), c.clone())?);
                }
                let acc = target.wire_node(t("acc"), self.einsum.clone(), &ins)?[0];
                let mut ins = vec![acc, target.add_const(t("ws1d"), self.ws.clone())?, dq[1]];
                if let Some(b) = &self.bias {
                    ins.push(target.add_const(t("bias1d"), b.clone())?);
                }
                Ok(target.wire_node(t("rescale"), self.rescale.clone(), &ins)?[0])
            }
            Int8Kernel::F32 => {
                let (w, bias) = self.f32_weights()?;
                let lead: String = (0..self.x_shape.len() - 1)
                    .map(|i| (b'a' + i as u8) as char)
                    .collect();
                let axes: AxesMapping = format!("{lead}y,yz->{lead}z").parse()?;
                let wc = target.add_const(t("wf32"), w)?;
                let mut y =
                    target.wire_node(t("f32"), EinSum::new(axes, f32::datum_type()), &[x, wc])?[0];
                if let Some(b) = bias {
                    let bc = target.add_const(t("biasf32"), b)?;
                    y = target.wire_node(
                        t("f32bias"),
                        tract_onnx::tract_core::ops::math::add(),
                        &[y, bc],
                    )?[0];
                }
                Ok(y)
            }
        }
    }
}

fn slice<T: Datum>(t: &Tensor) -> TractResult<&[T]> {
    t.try_as_plain_ram()?.as_slice::<T>()
}

/// The quantised layers of `model` in the fused form (`Rescale` reading an int8 `EinSum` of a
/// `DynQuant` and a constant weight). Anything else is left alone.
fn layers(model: &TypedModel) -> TractResult<Vec<Layer>> {
    let mut out = Vec::new();
    for node in &model.nodes {
        let Some(rescale) = node.op_as::<Rescale>() else {
            continue;
        };
        let Some(prefix) = node.name.strip_suffix(".q.rescale") else {
            continue;
        };
        let acc = model.node(node.inputs[0].node);
        let Some(einsum) = acc.op_as::<EinSum>() else {
            continue;
        };
        let dq_out = acc.inputs[0];
        let dq = model.node(dq_out.node);
        let Some(dqop) = dq.op_as::<DynQuant>() else {
            continue;
        };
        // The activation scale the Rescale reads must be this DynQuant's.
        if dq_out.slot != 0 || node.inputs[2] != OutletId::new(dq.id, 1) {
            continue;
        }
        let consts: Option<Vec<Arc<Tensor>>> = acc.inputs[1..]
            .iter()
            .map(|i| model.outlet_fact(*i).ok().and_then(|f| f.konst.clone()))
            .collect();
        let Some(consts) = consts else { continue };
        // The q_params inputs after the weight (bias, a0, a_scale, b0, b_scale, c0, c_scale)
        // must be MatMulInteger's: no bias, zero points 0, scales 1 (a plain i32 product).
        let scalar = |i: usize, v: f32| {
            consts
                .get(i)
                .is_some_and(|z| z.len() == 1 && z.cast_to_scalar::<f32>().is_ok_and(|x| x == v))
        };
        let zero_points_ok = consts.len() == 8
            && [
                (1, 0.0),
                (2, 0.0),
                (3, 1.0),
                (4, 0.0),
                (5, 1.0),
                (6, 0.0),
                (7, 1.0),
            ]
            .iter()
            .all(|&(i, v)| scalar(i, v));
        let w = &consts[0];
        let x = dq.inputs[0];
        let x_shape = match model.outlet_fact(x)?.shape.as_concrete() {
            Some(s) => s.to_vec(),
            None => continue,
        };
        let ws_fact = model.outlet_fact(node.inputs[1])?.konst.clone();
        let bias = if rescale.has_bias {
            model.outlet_fact(node.inputs[3])?.konst.clone()
        } else {
            None
        };
        let wshape = w.shape();
        let (Some(ws), true) = (ws_fact, zero_points_ok) else {
            continue;
        };
        if w.datum_type() != i8::datum_type()
            || wshape.len() < 2
            || wshape[..wshape.len() - 2].iter().any(|&d| d != 1)
            || x_shape.is_empty()
            || (rescale.has_bias && bias.is_none())
        {
            continue;
        }
        let (k, ldw) = (wshape[wshape.len() - 2], wshape[wshape.len() - 1]);
        if k == 0
            || *x_shape.last().unwrap() != k
            || rescale.out_n > ldw
            || ws.len() < rescale.out_n
        {
            continue;
        }
        out.push(Layer {
            prefix: prefix.to_string(),
            x,
            out: OutletId::new(node.id, 0),
            per_token: dqop.per_token,
            x_shape,
            k,
            n: rescale.out_n,
            w8: w.clone(),
            ldw,
            ws,
            bias,
            einsum: einsum.clone(),
            einsum_consts: consts,
            rescale: rescale.clone(),
        });
    }
    Ok(out)
}

/// At most this many rows are timed per candidate: relative speeds hold at the graphs' row
/// counts (192-768 tokens), and the calibration stays short.
pub const CALIB_ROWS: usize = 256;

/// Times `kernel` on `layer` with `rows` rows: the candidate is built and optimised as the
/// graph would run it. Best of up to `reps` runs after one warm-up; stops early once clearly
/// slower than `best` so far.
fn time_candidate(layer: &Layer, kernel: Int8Kernel, rows: usize, best: f64) -> TractResult<f64> {
    let mut shape = vec![1; layer.x_shape.len() - 1];
    *shape.last_mut().unwrap() = rows;
    shape.push(layer.k);
    let mut m = TypedModel::default();
    let x = m.add_source("x", f32::fact(&shape))?;
    let y = layer.wire(&mut m, x, kernel, None)?;
    m.select_output_outlets(&[y])?;
    m.declutter()?;
    super::matmul::swap_matmuls(&mut m)?;
    m.optimize()?;
    let plan = m.into_runnable()?;
    let len: usize = shape.iter().product();
    let xs: Vec<f32> = (0..len)
        .map(|i| ((i * 2654435761usize) % 2001) as f32 / 1000.0 - 1.0)
        .collect();
    let input = tensor1(&xs).into_shape(&shape)?.into_tvalue();
    let mut times = Vec::new();
    for rep in 0..4 {
        let t0 = Instant::now();
        plan.run(tvec!(input.clone()))?;
        let dt = t0.elapsed().as_secs_f64();
        if rep > 0 {
            times.push(dt);
        }
        // Clearly slower than the best so far: no need for more runs.
        if dt > 2.0 * best {
            times.push(dt);
            break;
        }
    }
    Ok(times.into_iter().fold(f64::INFINITY, f64::min))
}

/// The candidates worth timing on this CPU.
fn candidates() -> Vec<Int8Kernel> {
    let mut c = Vec::new();
    let isa = I8Isa::detect();
    if isa != I8Isa::Scalar {
        c.push(Int8Kernel::Ours(isa));
    }
    c.push(Int8Kernel::F32);
    c.push(Int8Kernel::Tract);
    c
}

fn cache_path() -> Option<PathBuf> {
    crate::runtime::user_cache_file("POINTST3R_KERNEL_CACHE", "int8-kernels.json")
}

/// Bumped whenever a kernel of ours changes speed: older measurements are then ignored.
const KERNELS_VERSION: u32 = 2;

/// What the cache is keyed by: a measurement holds for this CPU model and features, this
/// tract and this crate's kernels (whose speed it timed).
fn cpu_key() -> String {
    let f = crate::runtime::cpu::CpuFeatures::detect();
    format!(
        "{} | {} | tract {} | pointst3r {} kernels v{KERNELS_VERSION}",
        crate::runtime::cpu::cpu_name(),
        f.summary(),
        crate::runtime::cpu::TRACT_VERSION,
        env!("CARGO_PKG_VERSION")
    )
}

type Cache = BTreeMap<String, BTreeMap<String, String>>;

fn read_cache(path: &std::path::Path) -> Cache {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or_default()
}

/// Writes the cache atomically (temp file + rename); a cache that cannot be written only
/// costs the next load its measurement.
fn write_cache(path: &std::path::Path, cache: &Cache) {
    let Some(dir) = path.parent() else { return };
    if std::fs::create_dir_all(dir).is_err() {
        return;
    }
    let tmp = dir.join(format!(
        ".{}.{}.tmp",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("cache"),
        std::process::id()
    ));
    let Ok(text) = serde_json::to_string_pretty(cache) else {
        return;
    };
    if std::fs::write(&tmp, text).is_ok() && std::fs::rename(&tmp, path).is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
}

/// Serialises [`swap_int8_layers`] passes of graphs loading in parallel.
static SWAP_PASS: Mutex<()> = Mutex::new(());

/// Measurements made in this process, by shape key (a graph loaded twice measures once).
static MEASURED: Mutex<Option<HashMap<String, Int8Kernel>>> = Mutex::new(None);

/// Forgets this process's measurements (the cache file stays): the next load reads the
/// cache or measures again. For tests.
pub fn forget_measurements() {
    if let Ok(mut m) = MEASURED.lock() {
        *m = None;
    }
}

/// Replaces each quantised layer with the kernel `policy` gives it (see the module docs).
/// Run after `qops::fuse_rescale`, before tract's declutter. Returns the choices made.
pub fn swap_int8_layers(
    model: &mut TypedModel,
    policy: Int8Policy,
) -> TractResult<Vec<Int8Choice>> {
    let found = layers(model)?;
    if found.is_empty() {
        return Ok(Vec::new());
    }
    let policy = policy.resolve()?;
    // Graphs load in parallel: one pass at a time here, so that measurements do not run
    // against each other and every pass sees the cache entries the previous one wrote.
    let _one_at_a_time = SWAP_PASS.lock().unwrap_or_else(|e| e.into_inner());
    let key = cpu_key();
    let path = cache_path();
    let mut cache = match (&policy, &path) {
        (Int8Policy::Measure, Some(p)) => read_cache(p),
        _ => Cache::default(),
    };
    let mut cache_dirty = false;
    let mut choices = Vec::new();
    let mut patch = TypedModelPatch::default();
    let mut packed: HashMap<usize, Arc<PackedI8>> = HashMap::new();
    for layer in &found {
        let rows = layer.m().min(CALIB_ROWS);
        let shape_key = format!(
            "{}x{}x{}{}{}",
            layer.m(),
            layer.k,
            layer.n,
            if layer.per_token { " per-token" } else { "" },
            if layer.bias.is_some() { " bias" } else { "" }
        );
        let (kernel, why) = match policy {
            Int8Policy::Force(k) => (k, "forced".to_string()),
            _ => {
                let seen = MEASURED
                    .lock()
                    .ok()
                    .and_then(|m| m.as_ref().and_then(|m| m.get(&shape_key).copied()));
                let cached = cache
                    .get(&key)
                    .and_then(|c| c.get(&shape_key))
                    .and_then(|s| Int8Kernel::parse(s))
                    .filter(|k| !matches!(k, Int8Kernel::Ours(isa) if !isa.available()));
                match (seen, cached) {
                    (Some(k), _) => (k, "measured earlier in this process".to_string()),
                    (None, Some(k)) => (
                        k,
                        format!(
                            "cached ({})",
                            path.as_ref()
                                .map_or(String::new(), |p| p.display().to_string())
                        ),
                    ),
                    (None, None) => {
                        let mut best = (f64::INFINITY, Int8Kernel::Tract);
                        let mut notes = Vec::new();
                        for c in candidates() {
                            // A candidate that cannot be built here is passed over (the
                            // graph as it is, tract's, stays the fallback).
                            match time_candidate(layer, c, rows, best.0) {
                                Ok(t) => {
                                    notes.push(format!("{} {:.2} ms", c.name(), t * 1e3));
                                    if t < best.0 {
                                        best = (t, c);
                                    }
                                }
                                Err(e) => notes.push(format!("{} failed ({e})", c.name())),
                            }
                        }
                        if let Ok(mut m) = MEASURED.lock() {
                            m.get_or_insert_with(HashMap::new)
                                .insert(shape_key.clone(), best.1);
                        }
                        cache
                            .entry(key.clone())
                            .or_default()
                            .insert(shape_key.clone(), best.1.name());
                        cache_dirty = true;
                        (
                            best.1,
                            format!("measured at {rows} rows: {}", notes.join(", ")),
                        )
                    }
                }
            }
        };
        let pw = match kernel {
            Int8Kernel::Ours(isa) => {
                let id = Arc::as_ptr(&layer.w8) as usize;
                Some(match packed.get(&id) {
                    Some(p) if p.isa == isa => p.clone(),
                    _ => {
                        let p = Arc::new(layer.packed(isa)?);
                        packed.insert(id, p.clone());
                        p
                    }
                })
            }
            _ => None,
        };
        if kernel != Int8Kernel::Tract {
            let x = patch.tap_model(model, layer.x)?;
            let y = layer.wire(&mut patch, x, kernel, pw)?;
            patch.shunt_outside(model, layer.out, y)?;
        }
        choices.push(Int8Choice {
            layer: layer.prefix.clone(),
            m: layer.m(),
            k: layer.k,
            n: layer.n,
            kernel,
            why,
        });
    }
    patch.apply(model)?;
    *model = std::mem::take(model).into_compact()?;
    if cache_dirty {
        if let Some(p) = &path {
            // Entries of this CPU from other tract / kernel versions are stale: dropped.
            let cpu = key.split(" | tract ").next().unwrap_or(&key).to_string();
            cache.retain(|k, _| *k == key || !k.starts_with(&cpu));
            write_cache(p, &cache);
        }
    }
    if let Ok(mut c) = CHOICES.lock() {
        c.extend(choices.iter().cloned());
    }
    Ok(choices)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn policy_values_parse_or_are_refused() {
        assert_eq!(Int8Policy::parse("measure"), Ok(Int8Policy::Measure));
        assert_eq!(Int8Policy::parse(""), Ok(Int8Policy::Measure));
        assert_eq!(
            Int8Policy::parse("tract"),
            Ok(Int8Policy::Force(Int8Kernel::Tract))
        );
        assert_eq!(
            Int8Policy::parse("f32"),
            Ok(Int8Policy::Force(Int8Kernel::F32))
        );
        assert_eq!(
            Int8Policy::parse("avx2"),
            Ok(Int8Policy::Force(Int8Kernel::Ours(I8Isa::Avx2)))
        );
        let e = Int8Policy::parse("fast").unwrap_err();
        assert!(
            e.contains("POINTST3R_INT8_KERNEL")
                && e.contains("avx512bw")
                && e.contains("avx512vnni"),
            "{e}"
        );
        // Every kernel's cache name reads back as itself.
        for k in [
            Int8Kernel::Tract,
            Int8Kernel::F32,
            Int8Kernel::Ours(I8Isa::Scalar),
            Int8Kernel::Ours(I8Isa::Avx2),
            Int8Kernel::Ours(I8Isa::Avx512bw),
            Int8Kernel::Ours(I8Isa::AvxVnni),
            Int8Kernel::Ours(I8Isa::Avx512Vnni),
        ] {
            assert_eq!(Int8Kernel::parse(&k.name()), Some(k));
        }
        // A kernel this CPU lacks cannot be forced.
        for isa in [
            I8Isa::Avx2,
            I8Isa::Avx512bw,
            I8Isa::AvxVnni,
            I8Isa::Avx512Vnni,
        ] {
            let r = Int8Policy::Force(Int8Kernel::Ours(isa)).resolve();
            assert_eq!(r.is_ok(), isa.available());
        }
    }

    #[test]
    fn a_corrupt_or_missing_cache_reads_as_empty() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.json");
        assert!(read_cache(&p).is_empty());
        std::fs::write(&p, "[1, 2").unwrap();
        assert!(read_cache(&p).is_empty());
        let mut c = Cache::default();
        c.entry("cpu".into())
            .or_default()
            .insert("1x2x3".into(), "f32-dequantised".into());
        write_cache(&p, &c);
        assert_eq!(read_cache(&p), c);
        // No temporary file is left beside it.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
