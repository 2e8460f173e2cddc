//! The runtime: model bundles, the network's graphs under tract, the graph optimisation
//! passes, verification, resizing and CPU detection; our compute kernels ([`kernels`]) and the
//! tract operators that wrap them ([`ops`]).

pub mod bundle;
pub mod cpu;
pub mod kernels;
pub mod net;
pub mod ops;
pub mod optimize;
pub mod resize;
pub mod verified;

pub use bundle::Bundle;
pub use net::{
    Frame, FrameView, LoadOptions, Network, PairOutputs, PointmapOutputs, Session, Tokens,
};
/// A per-user cache file: `$<var>` if set (`off`: none), else
/// `$XDG_CACHE_HOME/pointst3r/<name>`, else `~/.cache/pointst3r/<name>`.
pub(crate) fn user_cache_file(var: &str, name: &str) -> Option<std::path::PathBuf> {
    use std::path::PathBuf;
    match std::env::var_os(var) {
        Some(v) if v == "off" => None,
        Some(v) if !v.is_empty() => Some(PathBuf::from(v)),
        _ => {
            let base = std::env::var_os("XDG_CACHE_HOME")
                .filter(|v| !v.is_empty())
                .map(PathBuf::from)
                .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))?;
            Some(base.join("pointst3r").join(name))
        }
    }
}
