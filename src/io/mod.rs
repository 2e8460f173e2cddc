//! File formats, the floor every reader stands on: image decoding ([`imageio`]), frame
//! sources for `track` ([`frames`]), `.npy` / `.npz` ([`npz`]), pickles ([`pickle`]), track
//! and query files ([`tracks`], with the track data types), atomic writes ([`atomic`]) and
//! the memory-mapped file helper they share ([`mmap`]). Nothing here knows a model or a
//! dataset: `data/` uses `io/`, never the reverse.

pub mod atomic;
pub mod frames;
pub mod imageio;
pub mod mmap;
pub mod npz;
pub mod pickle;
pub mod tracks;

pub use atomic::{save_png_atomic, write_atomic, write_atomic_with};
pub use mmap::{map_file, Bytes};
