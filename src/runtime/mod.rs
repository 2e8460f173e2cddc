//! The runtime: model bundles and (with tract) the network's graphs.

pub mod bundle;

pub use bundle::Bundle;
