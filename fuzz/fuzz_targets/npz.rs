//! `cargo +nightly fuzz run npz`: `.npy` parsing of arbitrary bytes, and the `.npz` reader on
//! them written to a file (it memory-maps its input). Must return errors, never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pointst3r::io::Bytes;
use pointst3r::io::npz::{parse_npy, NpzReader};

fuzz_target!(|data: &[u8]| {
    if let Ok(a) = parse_npy(Bytes::owned(data.to_vec())) {
        let _ = a.to_f32();
        let _ = a.to_bool();
        let _ = a.to_byte_strings();
    }
    let path = std::env::temp_dir().join(format!("pointst3r-fuzz-{}.npz", std::process::id()));
    if std::fs::write(&path, data).is_ok() {
        if let Ok(mut z) = NpzReader::open(&path) {
            for k in z.keys() {
                if let Ok(a) = z.read(&k) {
                    let _ = a.to_f32();
                    let _ = a.to_byte_strings();
                }
            }
        }
    }
});
