//! pointst3r: point tracking with PointSt3R on small CPUs.
//!
//! The crate is built in floors, arrows pointing down only:
//! - [`io`]: file formats (frames, npz, pickle, track files) and the memory-mapped helper;
//! - [`data`], [`synth`]: datasets over `io` and the synthetic benchmark generator;
//! - [`runtime`]: model bundles, the network's tract graphs, optimisation passes, CPU
//!   detection, our kernels ([`runtime::kernels`]) and the tract ops on them
//!   ([`runtime::ops`]);
//! - [`matcher`]: bilinear query sampling and the fused cosine top-k;
//! - [`tracker`]: the tracking procedure (batch and streaming) on `runtime` and `matcher`;
//! - [`metrics`], [`eval`], [`report`], [`viz`], [`calibrate`]: scoring, reports, pictures
//!   and int8 calibration.
//!
//! The names most users need are re-exported here: [`PointTracker`], [`Bundle`],
//! [`Network`], [`Query`], [`TrackerOptions`], ...
//!
//! ```no_run
//! use pointst3r::{Bundle, Network, PointTracker, Query, TrackerOptions};
//! # fn main() -> pointst3r::Result<()> {
//! let net = Network::load(&Bundle::open("models/pointst3r-small")?)?;
//! let queries = [Query { t: 0, x: 120.0, y: 80.0 }];
//! let tracker = PointTracker::new(net.into(), (640, 480), &queries, TrackerOptions::default())?;
//! # drop(tracker);
//! # Ok(()) }
//! ```

pub mod calibrate;
pub mod data;
pub mod error;
pub mod eval;
pub mod io;
pub mod matcher;
pub mod metrics;
pub mod report;
pub mod runtime;
pub mod synth;
pub mod tracker;
pub mod viz;

pub use error::{Error, Result};
pub use runtime::{Bundle, LoadOptions, Network};
pub use tracker::{
    Decode, ModelTracker, PixelConvention, PointTracker, Query, TrackPoint, TrackerOptions, Tracks,
    ViterbiParams,
};
