//! `cargo +nightly fuzz run pickle`: the unpickler on arbitrary bytes, then the TAP-Vid
//! record readers on whatever it accepts. Must return errors, never panic.
#![no_main]

use std::path::Path;

use libfuzzer_sys::fuzz_target;
use pointst3r::io::Bytes;
use pointst3r::io::pickle;

fuzz_target!(|data: &[u8]| {
    let path = Path::new("fuzz.pkl");
    if let Ok(v) = pickle::parse(&Bytes::owned(data.to_vec()), path) {
        let _ = pickle::looks_like_kinetics(&v);
        if let Ok(ds) = pointst3r::data::tapvid_pickle::from_value(path, v) {
            use pointst3r::data::Dataset;
            for i in 0..ds.len() {
                if let Ok(video) = ds.video(i) {
                    for t in 0..video.frames.len().min(4) {
                        let _ = video.frames.get(t, path);
                    }
                }
            }
        }
    }
});
