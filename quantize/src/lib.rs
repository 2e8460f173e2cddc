//! The pointst3r quantizer: reads a model bundle's ONNX graphs and writes fp16 / int8 variants.
//!
//! The quantizer itself is built in the quantization issue; this crate holds the precision
//! vocabulary shared by the runtime and the quantizer.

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
