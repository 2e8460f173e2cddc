//! pointst3r: point tracking with PointSt3R on small CPUs.
//!
//! This crate holds the dataset readers ([`data`]), the TAP-Vid metrics ([`metrics`]), the
//! synthetic benchmark generator ([`synth`]), evaluation ([`eval`]) and pictures ([`viz`]).

pub mod calibrate;
pub mod data;
pub mod error;
pub mod eval;
pub mod frames;
pub mod imageio;
pub mod matcher;
pub mod metrics;
pub mod npz;
pub mod pickle;
pub mod report;
pub mod runtime;
pub mod synth;
pub mod track_io;
pub mod viz;

pub use error::{Error, Result};
