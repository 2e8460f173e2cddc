//! The network under tract: the encoder graph (once per frame) and the decoder graph (once per
//! query-frame / target-frame pair), optimised for the bundle's fixed input size, built once.

use std::ops::Deref;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use tract_onnx::prelude::*;

use super::bundle::Bundle;
use crate::error::{Error, Result};

/// An RGB8 frame over any byte container: an owned [`image::RgbImage`], or a borrowed
/// [`FrameView`] of someone else's memory (a numpy array, a C caller's buffer).
pub type Frame<C> = image::ImageBuffer<image::Rgb<u8>, C>;

/// A borrowed RGB8 frame (packed rows of `3 * width` bytes), tracked without a copy.
pub type FrameView<'a> = Frame<&'a [u8]>;

type Plan = Arc<TypedSimplePlan>;

fn tract_err(path: &Path, what: &str, e: impl std::fmt::Display) -> Error {
    Error::format(path, format!("{what}: {e:#}"))
}

/// A frame's encoder output, kept for every pair the frame takes part in.
#[derive(Clone)]
pub struct Tokens(TValue);

/// Reusable tract run states, one set per worker thread: a run reuses its state instead of
/// spawning one per call.
pub struct Session {
    encoder: TypedSimpleState,
    decoder: TypedSimpleState,
    pointmap: Option<TypedSimpleState>,
}

/// The pointmap graph's outputs for one pair (3D only).
pub struct PointmapOutputs {
    values: TVec<TValue>,
    pts3d1: usize,
    pts3d2: usize,
}

impl PointmapOutputs {
    fn slice(&self, i: usize) -> &[f32] {
        self.values[i]
            .to_plain_array_view::<f32>()
            .ok()
            .and_then(|v| v.to_slice())
            .expect("pointmap outputs are contiguous f32 (checked in Network::pointmap)")
    }

    /// View 1's points `[H, W, 3]` in view 1's camera frame.
    pub fn pts3d1(&self) -> &[f32] {
        self.slice(self.pts3d1)
    }

    /// View 2's points `[H, W, 3]`, also in view 1's camera frame.
    pub fn pts3d2(&self) -> &[f32] {
        self.slice(self.pts3d2)
    }
}

/// What to load besides the encoder and decoder.
#[derive(Clone, Copy, Debug, Default)]
pub struct LoadOptions {
    /// Also load the pointmap graph (3D output).
    pub pointmap: bool,
    /// How each int8 layer's kernel is chosen (int8 bundles; see `int8linear`).
    pub int8_kernel: super::ops::int8linear::Int8Policy,
}

/// The decoder's outputs for one pair: those the runtime reads (see [`Network::load_with`]),
/// in the order of the bundle's `graphs.decoder.outputs`.
pub struct PairOutputs {
    values: TVec<TValue>,
    index: Arc<DecoderIndex>,
}

#[derive(Debug)]
struct DecoderIndex {
    desc1: usize,
    desc2: usize,
    vis1: Option<usize>,
    hooks1: Option<usize>,
    hooks2: Option<usize>,
    /// Descriptor maps are `[1, C, H, W]` (planar) rather than `[1, H, W, C]`.
    planar: bool,
}

impl PairOutputs {
    fn slice(&self, i: usize) -> &[f32] {
        self.values[i]
            .to_plain_array_view::<f32>()
            .ok()
            .and_then(|v| v.to_slice())
            .expect("decoder outputs are contiguous f32 (checked in Network::decode)")
    }

    /// Query-view (view 1) descriptors, `[H, W, C]` or `[C, H, W]` (see [`Network::planar`]).
    pub fn desc1(&self) -> &[f32] {
        self.slice(self.index.desc1)
    }

    /// Target-view (view 2) descriptors, same layout as [`PairOutputs::desc1`].
    pub fn desc2(&self) -> &[f32] {
        self.slice(self.index.desc2)
    }

    /// Query-view visibility logits `[H, W]` ("this pixel is visible in the other view").
    pub fn vis1(&self) -> Option<&[f32]> {
        self.index.vis1.map(|i| self.slice(i))
    }
}

/// The loaded network. Shared by reference between worker threads; each worker runs it in
/// its own [`Session`].
pub struct Network {
    bundle: Bundle,
    encoder: Plan,
    decoder: Plan,
    pointmap: Option<Plan>,
    paths: [PathBuf; 3],
    index: Arc<DecoderIndex>,
    width: u32,
    height: u32,
    desc_dim: usize,
    mean: [f32; 3],
    std: [f32; 3],
}

/// Process-wide tract settings, applied once before the first graph is loaded. Each stays
/// overridable by its environment variable (tract reads the environment before these).
///
/// * `TRACT_KEPT_PACK_BYTES=0`: by default a run state keeps every matmul pack node's packed
///   operand between runs (up to 64 MiB) to repack it in place. On our graphs (48 pack nodes
///   in the encoder, 130 in the decoder) refilling those long-lived buffers is slower than
///   packing into memory just freed (likely still in cache): the encoder's packing drops from
///   3.8 to 1.5 ms a run, and keeping none makes the small model's encoder ~10% and decoder
///   ~9% faster (one thread, AVX-512 Xeon; `examples/profile_graph.rs --time-only`, with and
///   without `TRACT_KEPT_PACK_BYTES=67108864`).
fn tract_settings() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // Fails only where something else in the process already set it globally: theirs stays.
        let _ = tract_onnx::tract_core::knobs::set_config_global("TRACT_KEPT_PACK_BYTES", "0");
    });
}

/// Floating-point and integer multiply-adds of one run of the plan, counted twice (a
/// multiply and an add), from each node's own cost (tract's matmuls, ours, fused attention).
fn plan_flops(plan: &Plan) -> f64 {
    use tract_onnx::tract_core::internal::Cost;
    let model = plan.model();
    let mut total = 0f64;
    for node in &model.nodes {
        let facts: Vec<&TypedFact> = node
            .inputs
            .iter()
            .filter_map(|o| model.outlet_fact(*o).ok())
            .collect();
        let Ok(costs) = node.op.cost(&facts) else {
            continue;
        };
        for (c, n) in costs {
            if let (Cost::FMA(_), Ok(v)) = (c, n.to_i64()) {
                total += 2.0 * v as f64;
            }
        }
    }
    total
}

/// The matmul kernels (`OptMatMul ... with [kernel]`) and our fused ops in a plan.
fn plan_kernels(plan: &Plan) -> std::collections::BTreeMap<String, usize> {
    let mut m = std::collections::BTreeMap::new();
    for node in &plan.model().nodes {
        let name = node.op.name();
        if name.starts_with("pointst3r.") {
            *m.entry(name.to_string()).or_default() += 1;
        }
        if name == "OptMatMul" {
            for line in node.op.info().unwrap_or_default() {
                let mut rest = line.as_str();
                while let Some(i) = rest.find("with [") {
                    let tail = &rest[i + 6..];
                    let Some(j) = tail.find(']') else { break };
                    for k in tail[..j].split(',') {
                        *m.entry(k.trim().to_string()).or_default() += 1;
                    }
                    rest = &tail[j..];
                }
            }
        }
    }
    m
}

/// Loads and optimises one graph; with `outputs`, only those outputs (by name, in that
/// order) stay, and whatever only the others need is cut from the plan.
/// With `embedded`, the graph and its weights are read from the executable's bytes
/// ([`super::bundle::Embedded`]) and `path` only names them.
fn load_plan(
    path: &Path,
    embedded: Option<&'static super::bundle::Embedded>,
    inputs: &[Vec<usize>],
    outputs: Option<&[&str]>,
    int8: super::ops::int8linear::Int8Policy,
) -> Result<Plan> {
    tract_settings();
    let mut phases = super::optimize::LoadPhases::new(path.file_name().map_or_else(
        || path.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    ));
    let mut model = match embedded {
        None => tract_onnx::onnx()
            .model_for_path(path)
            .map_err(|e| tract_err(path, "cannot load ONNX graph", e))?,
        Some(e) => parse_embedded(path, e)?,
    };
    phases.lap("parse");
    for (i, shape) in inputs.iter().enumerate() {
        model = model
            .with_input_fact(i, f32::fact(shape.clone()).into())
            .map_err(|e| tract_err(path, "bad input", e))?;
    }
    if let Some(names) = outputs {
        let outlets = names
            .iter()
            .map(|n| {
                model
                    .find_outlet_label(n)
                    .ok_or_else(|| Error::format(path, format!("no output named `{n}`")))
            })
            .collect::<Result<Vec<_>>>()?;
        model
            .select_output_outlets(&outlets)
            .map_err(|e| tract_err(path, "cannot select outputs", e))?;
    }
    let plan = super::optimize::optimize_timed(model, int8, &mut phases)
        .map_err(|e| tract_err(path, "cannot optimise graph", e))?
        .into_runnable()
        .map_err(|e| tract_err(path, "cannot plan graph", e))?;
    phases.lap("plan");
    Ok(plan)
}

/// Serves a graph's external data from an embedded bundle's files (by `location`, which
/// [`super::bundle::Bundle::open_embedded`] checked names one of them, in bounds).
struct EmbeddedData(&'static super::bundle::Embedded);

impl tract_onnx::data_resolver::ModelDataResolver for EmbeddedData {
    fn read_bytes_from_path(
        &self,
        _buf: &mut Vec<u8>,
        p: &Path,
        _offset: usize,
        _length: Option<usize>,
    ) -> TractResult<()> {
        tract_onnx::tract_core::internal::bail!(
            "{}: an embedded bundle reads no files ({} was asked for)",
            self.0.label().display(),
            p.display()
        )
    }

    fn read_external(
        &self,
        buf: &mut Vec<u8>,
        _model_dir: &str,
        location: &str,
        offset: usize,
        length: Option<usize>,
    ) -> TractResult<()> {
        let Some(data) = self.0.file(location) else {
            tract_onnx::tract_core::internal::bail!(
                "`{location}` is not a file of the embedded bundle"
            )
        };
        let end = length.map_or(Some(data.len()), |l| offset.checked_add(l));
        match end.filter(|&e| offset <= e && e <= data.len()) {
            Some(end) => {
                buf.extend_from_slice(&data[offset..end]);
                Ok(())
            }
            None => tract_onnx::tract_core::internal::bail!(
                "bytes {offset}..{end:?} of `{location}`, which has {}",
                data.len()
            ),
        }
    }
}

/// Parses the graph `path` names from an embedded bundle's bytes.
fn parse_embedded(
    path: &Path,
    e: &'static super::bundle::Embedded,
) -> Result<tract_onnx::prelude::InferenceModel> {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned());
    let bytes = name
        .as_deref()
        .and_then(|n| e.file(n))
        .ok_or_else(|| Error::format(path, "not a file of the embedded bundle"))?;
    let mut onnx = tract_onnx::onnx();
    onnx.provider = std::sync::Arc::new(EmbeddedData(e));
    let proto = onnx
        .proto_model_for_read(&mut std::io::Cursor::new(bytes))
        .map_err(|err| tract_err(path, "cannot load ONNX graph", err))?;
    let dir = e.label();
    let parsed = onnx
        .parse(&proto, dir.to_str())
        .map_err(|err| tract_err(path, "cannot load ONNX graph", err))?;
    if !parsed.unresolved_inputs.is_empty() {
        return Err(Error::format(
            path,
            format!("unresolved inputs {:?}", parsed.unresolved_inputs),
        ));
    }
    Ok(parsed.model)
}

impl Network {
    /// Loads and optimises the bundle's encoder and decoder graphs.
    pub fn load(bundle: &Bundle) -> Result<Self> {
        Self::load_with(bundle, LoadOptions::default())
    }

    /// As [`Network::load`], with the pointmap graph too when `opts.pointmap`.
    pub fn load_with(bundle: &Bundle, opts: LoadOptions) -> Result<Self> {
        let m = bundle.manifest();
        let graph = |name: &str| -> Result<(PathBuf, &super::bundle::GraphSpec)> {
            let spec = m.graphs.get(name).ok_or_else(|| {
                Error::field(
                    bundle.manifest_path(),
                    "graphs",
                    format!("no `{name}` graph"),
                )
            })?;
            Ok((bundle.dir().join(&spec.file), spec))
        };
        let (epath, espec) = graph("encoder")?;
        let (dpath, dspec) = graph("decoder")?;
        let dec_inputs: Vec<Vec<usize>> = dspec.inputs.iter().map(|t| t.shape.clone()).collect();
        let tokens_shape = &espec.outputs[0].shape;
        if dec_inputs.len() != 2 || dec_inputs.iter().any(|s| s != tokens_shape) {
            return Err(Error::field(
                bundle.manifest_path(),
                "graphs.decoder.inputs",
                format!("{dec_inputs:?}, expected two inputs shaped like the encoder's output {tokens_shape:?}"),
            ));
        }
        // The decoder outputs the runtime reads: both descriptor maps, the query view's
        // visibility, and the DPT hook maps when the pointmap graph is loaded. The others
        // (descriptor confidences, the target view's visibility: its head costs ~4 % of the
        // decoder) are cut from the plan.
        let read: Vec<&str> = dspec
            .outputs
            .iter()
            .map(|t| t.name.as_str())
            .filter(|n| {
                matches!(*n, "desc1" | "desc2" | "vis1")
                    || (opts.pointmap && matches!(*n, "hooks1" | "hooks2"))
            })
            .collect();
        let pos = |name: &str| read.iter().position(|n| *n == name);
        let desc1 = pos("desc1").expect("validated by Bundle::open");
        let desc1_shape = &dspec
            .outputs
            .iter()
            .find(|t| t.name == "desc1")
            .expect("validated by Bundle::open")
            .shape;
        let mut pmpath = bundle.dir().join("pointmap.onnx");
        let mut pm_shapes = None;
        if opts.pointmap {
            let (path, pspec) = graph("pointmap")?;
            pmpath = path;
            let names: Vec<&str> = pspec.inputs.iter().map(|t| t.name.as_str()).collect();
            let outs: Vec<&str> = pspec.outputs.iter().map(|t| t.name.as_str()).collect();
            if names != ["tokens1", "tokens2", "hooks1", "hooks2"]
                || !outs.contains(&"pts3d1")
                || !outs.contains(&"pts3d2")
                || pos("hooks1").is_none()
                || pos("hooks2").is_none()
            {
                return Err(Error::field(
                    bundle.manifest_path(),
                    "graphs.pointmap",
                    format!(
                        "inputs {names:?} / outputs {outs:?}: expected inputs tokens1, tokens2, \
                         hooks1, hooks2 (the last two from the decoder) and outputs pts3d1, pts3d2"
                    ),
                ));
            }
            pm_shapes = Some(
                pspec
                    .inputs
                    .iter()
                    .map(|t| t.shape.clone())
                    .collect::<Vec<_>>(),
            );
        }
        // The graphs are parsed and optimised in parallel (tract's passes are single-threaded):
        // the encoder and the pointmap graph beside the decoder.
        let enc_inputs = [espec.inputs[0].shape.clone()];
        let emb = bundle.embedded();
        let (encoder, decoder, pointmap) = std::thread::scope(|s| {
            let enc = s.spawn(|| load_plan(&epath, emb, &enc_inputs, None, opts.int8_kernel));
            let pm = pm_shapes
                .as_ref()
                .map(|shapes| s.spawn(|| load_plan(&pmpath, emb, shapes, None, opts.int8_kernel)));
            let dec = load_plan(&dpath, emb, &dec_inputs, Some(&read), opts.int8_kernel);
            let join = |h: std::thread::ScopedJoinHandle<'_, Result<Plan>>| {
                h.join().unwrap_or_else(|_| {
                    Err(Error::Invalid(
                        "internal: a graph-loading thread panicked".into(),
                    ))
                })
            };
            (join(enc), dec, pm.map(join))
        });
        let (encoder, decoder, pointmap) = (encoder?, decoder?, pointmap.transpose()?);
        let index = DecoderIndex {
            desc1,
            desc2: pos("desc2").expect("validated by Bundle::open"),
            vis1: pos("vis1"),
            hooks1: pos("hooks1"),
            hooks2: pos("hooks2"),
            planar: desc1_shape[1] == m.desc_dim && desc1_shape[3] != m.desc_dim,
        };
        Ok(Network {
            bundle: bundle.clone(),
            encoder,
            decoder,
            pointmap,
            paths: [epath, dpath, pmpath],
            index: Arc::new(index),
            width: m.input.width,
            height: m.input.height,
            desc_dim: m.desc_dim,
            mean: m.input.mean,
            std: m.input.std,
        })
    }

    /// The bundle this network came from.
    pub fn bundle(&self) -> &Bundle {
        &self.bundle
    }

    /// Per loaded graph (`encoder`, `decoder`, `pointmap`): the matmul kernels tract chose
    /// for it, with how many matmuls use each, and how many nodes of each of our own ops.
    pub fn kernels(&self) -> Vec<(&'static str, std::collections::BTreeMap<String, usize>)> {
        let mut out = vec![
            ("encoder", plan_kernels(&self.encoder)),
            ("decoder", plan_kernels(&self.decoder)),
        ];
        if let Some(p) = &self.pointmap {
            out.push(("pointmap", plan_kernels(p)));
        }
        out
    }

    /// Per loaded graph: the FLOPs of one run (multiply-adds counted as two), from the
    /// optimised plans' own costs. The roofline of `pointst3r info --bench`.
    pub fn flops(&self) -> Vec<(&'static str, f64)> {
        let mut out = vec![
            ("encoder", plan_flops(&self.encoder)),
            ("decoder", plan_flops(&self.decoder)),
        ];
        if let Some(p) = &self.pointmap {
            out.push(("pointmap", plan_flops(p)));
        }
        out
    }

    /// The network's input (width, height); descriptor maps have this size too.
    pub fn input_size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// Descriptor dimension.
    pub fn desc_dim(&self) -> usize {
        self.desc_dim
    }

    /// Whether descriptor maps come planar (`[C, H, W]`) rather than `[H, W, C]`.
    pub fn planar(&self) -> bool {
        self.index.planar
    }

    /// Whether the pointmap graph is loaded (3D output available).
    pub fn has_pointmap(&self) -> bool {
        self.pointmap.is_some()
    }

    /// Fresh run states for one worker thread.
    pub fn session(&self) -> Result<Session> {
        let spawn = |plan: &Plan, path: &Path| {
            plan.spawn()
                .map_err(|e| tract_err(path, "cannot create run state", e))
        };
        Ok(Session {
            encoder: spawn(&self.encoder, &self.paths[0])?,
            decoder: spawn(&self.decoder, &self.paths[1])?,
            pointmap: match &self.pointmap {
                Some(p) => Some(spawn(p, &self.paths[2])?),
                None => None,
            },
        })
    }

    /// Resizes (Pillow's LANCZOS, byte-exact, aspect ratio not kept, as PointSt3R's
    /// evaluation) and normalises a frame into `[1, 3, H, W]`.
    pub fn preprocess<C: Deref<Target = [u8]>>(&self, frame: &Frame<C>) -> Tensor {
        let (w, h) = (self.width as usize, self.height as usize);
        let resized;
        let img: &[u8] = if frame.dimensions() == (self.width, self.height) {
            &frame.as_raw()[..w * h * 3]
        } else {
            resized = super::resize::resize_lanczos_pil(frame, self.width, self.height);
            resized.as_raw()
        };
        let mut input = vec![0f32; 3 * h * w];
        let (planes, rest) = input.split_at_mut(2 * h * w);
        let (r, g) = planes.split_at_mut(h * w);
        let b = rest;
        let k: [f32; 3] = std::array::from_fn(|c| 1.0 / (255.0 * self.std[c]));
        let o: [f32; 3] = std::array::from_fn(|c| self.mean[c] / self.std[c]);
        for (i, p) in img.chunks_exact(3).enumerate() {
            r[i] = f32::from(p[0]) * k[0] - o[0];
            g[i] = f32::from(p[1]) * k[1] - o[1];
            b[i] = f32::from(p[2]) * k[2] - o[2];
        }
        Tensor::from_shape(&[1, 3, h, w], &input).expect("shape matches")
    }

    /// Preprocesses a frame and runs the encoder (a one-off run state; see
    /// [`Network::encode_in`]).
    pub fn encode<C: Deref<Target = [u8]>>(&self, frame: &Frame<C>) -> Result<Tokens> {
        self.encode_in(&mut self.session()?, frame)
    }

    /// Preprocesses a frame and runs the encoder in `session`.
    pub fn encode_in<C: Deref<Target = [u8]>>(
        &self,
        session: &mut Session,
        frame: &Frame<C>,
    ) -> Result<Tokens> {
        let tensor = self.preprocess(frame);
        let mut out = session
            .encoder
            .run(tvec!(tensor.into()))
            .map_err(|e| tract_err(&self.paths[0], "encoder failed", e))?;
        Ok(Tokens(out.remove(0)))
    }

    /// Runs the decoder and heads for (query frame, target frame) (a one-off run state).
    pub fn decode(&self, query: &Tokens, target: &Tokens) -> Result<PairOutputs> {
        self.decode_in(&mut self.session()?, query, target)
    }

    /// Runs the decoder and heads for (query frame, target frame) in `session`.
    pub fn decode_in(
        &self,
        session: &mut Session,
        query: &Tokens,
        target: &Tokens,
    ) -> Result<PairOutputs> {
        let dpath = &self.paths[1];
        let values = session
            .decoder
            .run(tvec!(query.0.clone(), target.0.clone()))
            .map_err(|e| tract_err(dpath, "decoder failed", e))?;
        check_f32(dpath, &values)?;
        Ok(PairOutputs {
            values,
            index: self.index.clone(),
        })
    }

    /// Runs the pointmap graph (DPT heads) for a decoded pair in `session`. Needs the network
    /// loaded with [`LoadOptions::pointmap`].
    pub fn pointmap_in(
        &self,
        session: &mut Session,
        query: &Tokens,
        target: &Tokens,
        pair: &PairOutputs,
    ) -> Result<PointmapOutputs> {
        let path = &self.paths[2];
        let state = session.pointmap.as_mut().ok_or_else(|| {
            Error::Invalid("3D output needs the network loaded with the pointmap graph".into())
        })?;
        let (h1, h2) = match (self.index.hooks1, self.index.hooks2) {
            (Some(a), Some(b)) => (pair.values[a].clone(), pair.values[b].clone()),
            _ => {
                return Err(Error::format(
                    path,
                    "the decoder has no hooks1/hooks2 outputs",
                ))
            }
        };
        let values = state
            .run(tvec!(query.0.clone(), target.0.clone(), h1, h2))
            .map_err(|e| tract_err(path, "pointmap failed", e))?;
        check_f32(path, &values)?;
        let names = &self.bundle.manifest().graphs["pointmap"].outputs;
        let pos = |n: &str| names.iter().position(|t| t.name == n).expect("validated");
        Ok(PointmapOutputs {
            values,
            pts3d1: pos("pts3d1"),
            pts3d2: pos("pts3d2"),
        })
    }
}

fn check_f32(path: &Path, values: &TVec<TValue>) -> Result<()> {
    for (i, v) in values.iter().enumerate() {
        if v.datum_type() != f32::datum_type() {
            return Err(Error::format(
                path,
                format!("output {i} is {:?}, expected f32", v.datum_type()),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The decoder plan keeps only the outputs the runtime reads (no descriptor confidences,
    /// no target-view visibility; hook maps only with the pointmap graph), and those equal the
    /// full graph's bit for bit.
    #[test]
    fn decoder_keeps_only_the_outputs_read() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/pointst3r-small");
        let bundle = Bundle::open(&dir).unwrap();
        let net = Network::load(&bundle).unwrap();
        let frame = |seed: u32| {
            let (w, h) = net.input_size();
            image::RgbImage::from_fn(w, h, |x, y| {
                let v = (x * 7 + y * 13 + seed * 31) % 251;
                image::Rgb([v as u8, (v * 3 % 256) as u8, (255 - v) as u8])
            })
        };
        let (a, b) = (
            net.encode(&frame(1)).unwrap(),
            net.encode(&frame(2)).unwrap(),
        );
        let out = net.decode(&a, &b).unwrap();
        assert_eq!(out.values.len(), 3, "desc1, desc2, vis1");
        assert!(net.index.hooks1.is_none() && net.index.hooks2.is_none());

        let with_pointmap = Network::load_with(
            &bundle,
            LoadOptions {
                pointmap: true,
                ..Default::default()
            },
        )
        .unwrap();
        let out3 = with_pointmap.decode(&a, &b).unwrap();
        assert_eq!(out3.values.len(), 5, "desc1, desc2, vis1, hooks1, hooks2");

        let dspec = &bundle.manifest().graphs["decoder"];
        let shapes: Vec<Vec<usize>> = dspec.inputs.iter().map(|t| t.shape.clone()).collect();
        let full = load_plan(
            &dir.join(&dspec.file),
            None,
            &shapes,
            None,
            Default::default(),
        )
        .unwrap();
        let all = full.run(tvec!(a.0.clone(), b.0.clone())).unwrap();
        assert_eq!(all.len(), dspec.outputs.len());
        let by_name = |name: &str| {
            let i = dspec.outputs.iter().position(|t| t.name == name).unwrap();
            all[i]
                .to_plain_array_view::<f32>()
                .unwrap()
                .iter()
                .copied()
                .collect::<Vec<f32>>()
        };
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(out.desc1()), bits(&by_name("desc1")));
        assert_eq!(bits(out.desc2()), bits(&by_name("desc2")));
        assert_eq!(bits(out.vis1().unwrap()), bits(&by_name("vis1")));
    }
}
