//! The runtime: model bundles, the network's graphs under tract, and the tracker.

pub mod attention;
pub mod bundle;
pub mod cpu;
pub mod i8gemm;
pub mod int8linear;
pub mod net;
pub mod optimize;
pub mod qops;
pub mod resize;
pub mod sgemm;
pub mod tracker;
pub mod verified;

pub use bundle::Bundle;
pub use net::{LoadOptions, Network, PairOutputs, PointmapOutputs, Session, Tokens};
pub use tracker::{
    ModelTracker, PixelConvention, PointTracker, Query, TrackPoint, TrackerOptions, Tracks,
};
