//! `cargo +nightly fuzz run frames fuzz/seeds/frames`: frame decoding (JPEG through
//! libjpeg-turbo, PNG through the `image` crate) of arbitrary bytes. Must return errors, never
//! panic or abort; a decoded frame has the size its header announced.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pointst3r::io::imageio::{decode_rgb, decoded_size};

fuzz_target!(|data: &[u8]| {
    let size = decoded_size(data);
    if let Ok(img) = decode_rgb(data) {
        assert_eq!(img.as_raw().len(), img.width() as usize * img.height() as usize * 3);
        if let Ok(s) = size {
            assert_eq!(s, img.dimensions());
        }
    }
});
