//! The network under tract: the encoder graph (once per frame) and the decoder graph (once per
//! query-frame / target-frame pair), optimised for the bundle's fixed input size, built once.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use image::RgbImage;
use tract_onnx::prelude::*;

use super::bundle::Bundle;
use crate::error::{Error, Result};

type Plan = Arc<TypedSimplePlan>;

fn tract_err(path: &Path, what: &str, e: impl std::fmt::Display) -> Error {
    Error::format(path, format!("{what}: {e:#}"))
}

/// A frame's encoder output, kept for every pair the frame takes part in.
#[derive(Clone)]
pub struct Tokens(TValue);

/// The decoder's outputs for one pair, in the order of the bundle's `graphs.decoder.outputs`.
pub struct PairOutputs {
    values: TVec<TValue>,
    index: Arc<DecoderIndex>,
}

#[derive(Debug)]
struct DecoderIndex {
    desc1: usize,
    desc2: usize,
    vis1: Option<usize>,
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

/// The loaded network.
pub struct Network {
    bundle: Bundle,
    encoder: Plan,
    decoder: Plan,
    index: Arc<DecoderIndex>,
    width: u32,
    height: u32,
    desc_dim: usize,
    mean: [f32; 3],
    std: [f32; 3],
}

fn load_plan(path: &Path, inputs: &[Vec<usize>]) -> Result<Plan> {
    let mut model = tract_onnx::onnx()
        .model_for_path(path)
        .map_err(|e| tract_err(path, "cannot load ONNX graph", e))?;
    for (i, shape) in inputs.iter().enumerate() {
        model = model
            .with_input_fact(i, f32::fact(shape.clone()).into())
            .map_err(|e| tract_err(path, "bad input", e))?;
    }
    model
        .into_optimized()
        .map_err(|e| tract_err(path, "cannot optimise graph", e))?
        .into_runnable()
        .map_err(|e| tract_err(path, "cannot plan graph", e))
}

impl Network {
    /// Loads and optimises the bundle's encoder and decoder graphs.
    pub fn load(bundle: &Bundle) -> Result<Self> {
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
        let encoder = load_plan(&epath, &[espec.inputs[0].shape.clone()])?;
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
        let decoder = load_plan(&dpath, &dec_inputs)?;
        let pos = |name: &str| dspec.outputs.iter().position(|t| t.name == name);
        let desc1 = pos("desc1").expect("validated by Bundle::open");
        let index = DecoderIndex {
            desc1,
            desc2: pos("desc2").expect("validated by Bundle::open"),
            vis1: pos("vis1"),
            planar: dspec.outputs[desc1].shape[1] == m.desc_dim
                && dspec.outputs[desc1].shape[3] != m.desc_dim,
        };
        Ok(Network {
            bundle: bundle.clone(),
            encoder,
            decoder,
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

    /// Resizes (Lanczos3, aspect ratio not kept, as PointSt3R's evaluation) and normalises a
    /// frame, then runs the encoder.
    pub fn encode(&self, frame: &RgbImage) -> Result<Tokens> {
        let (w, h) = (self.width as usize, self.height as usize);
        let resized;
        let img = if frame.dimensions() == (self.width, self.height) {
            frame
        } else {
            resized = image::imageops::resize(
                frame,
                self.width,
                self.height,
                image::imageops::FilterType::Lanczos3,
            );
            &resized
        };
        let mut input = vec![0f32; 3 * h * w];
        for (i, p) in img.pixels().enumerate() {
            for c in 0..3 {
                input[c * h * w + i] = (f32::from(p.0[c]) / 255.0 - self.mean[c]) / self.std[c];
            }
        }
        let tensor = Tensor::from_shape(&[1, 3, h, w], &input).expect("shape matches");
        let epath = self.bundle.graph_path("encoder").expect("validated");
        let mut out = self
            .encoder
            .run(tvec!(tensor.into()))
            .map_err(|e| tract_err(&epath, "encoder failed", e))?;
        Ok(Tokens(out.remove(0)))
    }

    /// Runs the decoder and heads for (query frame, target frame).
    pub fn decode(&self, query: &Tokens, target: &Tokens) -> Result<PairOutputs> {
        let dpath = self.bundle.graph_path("decoder").expect("validated");
        let values = self
            .decoder
            .run(tvec!(query.0.clone(), target.0.clone()))
            .map_err(|e| tract_err(&dpath, "decoder failed", e))?;
        for (i, v) in values.iter().enumerate() {
            if v.datum_type() != f32::datum_type() {
                return Err(Error::format(
                    &dpath,
                    format!("output {i} is {:?}, expected f32", v.datum_type()),
                ));
            }
        }
        Ok(PairOutputs {
            values,
            index: self.index.clone(),
        })
    }
}
