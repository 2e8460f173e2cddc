//! Helpers shared by the integration tests that run the committed model on the bundled clip.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use pointst3r::{Bundle, Network};

/// The repository.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

/// The first `n` frames of the bundled clip (`assets/clip`).
pub fn clip(n: usize) -> Vec<image::RgbImage> {
    (0..n)
        .map(|i| {
            pointst3r::io::imageio::read_rgb(&root().join(format!("assets/clip/{i:05}.jpg")))
                .unwrap()
        })
        .collect()
}

/// The committed fp32 model.
pub fn net() -> Arc<Network> {
    let bundle = Bundle::open(root().join("models/pointst3r-small")).unwrap();
    Arc::new(Network::load(&bundle).unwrap())
}
