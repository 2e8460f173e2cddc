//! `cargo +nightly fuzz run queries fuzz/seeds/queries`: the query CSV parser (`track --queries`)
//! on arbitrary text. Must return errors, never panic; whatever it accepts is inside the frame.
#![no_main]

use libfuzzer_sys::fuzz_target;
use pointst3r::io::tracks::parse_queries;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    for size in [(512, 384), (1, 1)] {
        if let Ok(q) = parse_queries(text, size) {
            for p in q {
                assert!(p.x.is_finite() && p.y.is_finite());
                assert!(p.x >= 0.0 && p.y >= 0.0);
                assert!(p.x <= size.0 as f32 && p.y <= size.1 as f32);
            }
        }
    }
});
