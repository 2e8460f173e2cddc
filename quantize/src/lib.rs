//! The pointst3r quantizer: reads a model bundle's ONNX graphs (`tract_onnx::pb`) and writes
//! fp16 / int8 / int8-weights variants as new bundles with their own model cards.
//!
//! * `fp16`: f32 initialisers stored as f16 with a `Cast` in front; compute stays f32 on x86
//!   (the runtime folds the casts at load: no per-run casts).
//! * `int8-weights`: weights int8, symmetric, one scale per output channel, dequantised by a
//!   `Cast` + `Mul` the runtime folds at load: int8 on disk, f32 compute.
//! * `int8`: as `int8-weights` for the convolutions; every MatMul with a constant weight
//!   computed in int8: dynamic symmetric activation scales (per token by default),
//!   `MatMulInteger`, rescale by activation scale x per-channel weight scale in f32. LayerNorm,
//!   Softmax, GELU, residual adds and the attention products (no constant weight) stay f32.

pub mod bundle;
pub mod onnx_io;
pub mod passes;

use std::path::{Path, PathBuf};

pub use bundle::{quantize_bundle, BundleOptions, BundleReport};
pub use passes::{GraphOptions, LayerPrecision};

/// Numeric precision of a model bundle's weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    Fp32,
    Fp16,
    Int8,
    Int8Weights,
}

impl Precision {
    /// The name used in `model.json` and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Fp16 => "fp16",
            Precision::Int8 => "int8",
            Precision::Int8Weights => "int8-weights",
        }
    }

    /// Parses the name used in `model.json` and on the command line.
    pub fn parse(s: &str) -> Option<Self> {
        [Self::Fp32, Self::Fp16, Self::Int8, Self::Int8Weights]
            .into_iter()
            .find(|p| p.as_str() == s)
    }
}

/// Quantizer errors: each names the file and, where there is one, the field.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: field `{field}`: {msg}", path.display())]
    Field {
        path: PathBuf,
        field: String,
        msg: String,
    },
    #[error("{}: {msg}", path.display())]
    Format { path: PathBuf, msg: String },
    #[error("{0}")]
    Invalid(String),
}

impl Error {
    pub(crate) fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
    pub(crate) fn field(path: impl AsRef<Path>, field: &str, msg: impl Into<String>) -> Self {
        Error::Field {
            path: path.as_ref().to_path_buf(),
            field: field.into(),
            msg: msg.into(),
        }
    }
    pub(crate) fn format(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            msg: msg.into(),
        }
    }
}

/// The quantizer's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for p in [
            Precision::Fp32,
            Precision::Fp16,
            Precision::Int8,
            Precision::Int8Weights,
        ] {
            assert_eq!(Precision::parse(p.as_str()), Some(p));
        }
        assert_eq!(Precision::parse("bf16"), None);
    }
}
