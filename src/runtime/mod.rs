//! The runtime: model bundles, the network's graphs under tract, and the tracker.

pub mod bundle;
pub mod net;
pub mod tracker;

pub use bundle::Bundle;
pub use net::Network;
pub use tracker::ModelTracker;
