//! The int8 kernel dispatch on the committed int8 bundle: every layer gets a kernel measured
//! on this CPU, the choice is cached per CPU in the cache file (written atomically; a corrupt
//! one is replaced), and a forced kernel is honoured. One test in this binary: it sets the
//! process's environment before anything reads it.

use std::path::Path;

use pointst3r::runtime::ops::int8linear::{int8_choices, Int8Kernel, Int8Policy};
use pointst3r::{Bundle, LoadOptions, Network};

#[test]
fn kernels_are_measured_cached_and_forced() {
    let tmp = tempfile::tempdir().unwrap();
    let cache = tmp.path().join("sub").join("int8-kernels.json");
    std::env::set_var("POINTST3R_KERNEL_CACHE", &cache);
    std::env::remove_var("POINTST3R_INT8_KERNEL");
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/pointst3r-small-int8");
    let bundle = Bundle::open(&dir).unwrap();

    // First load: measured, and the cache written.
    let net = Network::load(&bundle).unwrap();
    let first = int8_choices();
    assert!(first.len() >= 24, "{} int8 layers", first.len());
    assert!(
        first.iter().any(|c| c.why.starts_with("measured at")),
        "{first:?}"
    );
    for c in &first {
        eprintln!(
            "{} {}x{}x{} {} ({})",
            c.layer,
            c.m,
            c.k,
            c.n,
            c.kernel.name(),
            c.why
        );
    }
    let text = std::fs::read_to_string(&cache).expect("cache written");
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    let per_cpu = json.as_object().unwrap();
    assert_eq!(per_cpu.len(), 1, "{text}");
    let (cpu, shapes) = per_cpu.iter().next().unwrap();
    assert!(cpu.contains("tract 0.23.10"), "{cpu}");
    assert!(!shapes.as_object().unwrap().is_empty());
    drop(net);

    // Entries of this CPU from another tract / kernel version are dropped when the cache is
    // written again; another CPU's stay.
    let prefix = format!(
        "{} | {}",
        pointst3r::runtime::cpu::cpu_name(),
        pointst3r::runtime::cpu::CpuFeatures::detect().summary()
    );
    let stale = format!("{prefix} | tract 0.0.1 | pointst3r 0.0.1 kernels v0");
    let seeded = serde_json::json!({
        stale.clone(): {"1x2x3": "tract-int8"},
        "Another CPU | x86_64 | tract 0.23.10 | pointst3r 0.1.0 kernels v1": {"1x2x3": "f32-dequantised"},
    });
    std::fs::write(&cache, seeded.to_string()).unwrap();
    pointst3r::runtime::ops::int8linear::forget_measurements();
    Network::load(&bundle).unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cache).unwrap()).unwrap();
    let keys: Vec<&String> = json.as_object().unwrap().keys().collect();
    assert_eq!(keys.len(), 2, "{keys:?}");
    assert!(!keys.contains(&&stale) && keys.iter().any(|k| k.starts_with("Another CPU")));

    // A corrupt cache file is replaced by a valid one (forgetting this process's results
    // first, so the load must measure again).
    std::fs::write(&cache, b"{ not json").unwrap();
    pointst3r::runtime::ops::int8linear::forget_measurements();
    let before = int8_choices().len();
    Network::load(&bundle).unwrap();
    let again = &int8_choices()[before..];
    assert!(
        again.iter().all(|c| c.why.starts_with("measured")),
        "{again:?}"
    );
    let text = std::fs::read_to_string(&cache).unwrap();
    assert!(
        serde_json::from_str::<serde_json::Value>(&text).is_ok(),
        "{text}"
    );

    // Next load (in a fresh process this is the path taken): read from the cache.
    pointst3r::runtime::ops::int8linear::forget_measurements();
    let before = int8_choices().len();
    Network::load(&bundle).unwrap();
    let cached = &int8_choices()[before..];
    assert!(
        cached.iter().all(|c| c.why.starts_with("cached")),
        "{cached:?}"
    );
    // The same kernels as measured, layer by layer.
    let k = |v: &[pointst3r::runtime::ops::int8linear::Int8Choice]| {
        v.iter().map(|c| c.kernel).collect::<Vec<_>>()
    };
    assert_eq!(k(cached), k(again));

    // Forced: every layer takes it, whatever was measured.
    let before = int8_choices().len();
    let opts = LoadOptions {
        int8_kernel: Int8Policy::Force(Int8Kernel::F32),
        ..Default::default()
    };
    Network::load_with(&bundle, opts).unwrap();
    let forced = &int8_choices()[before..];
    assert!(forced
        .iter()
        .all(|c| c.kernel == Int8Kernel::F32 && c.why == "forced"));

    // A bad POINTST3R_INT8_KERNEL value is an error naming the variable.
    std::env::set_var("POINTST3R_INT8_KERNEL", "fastest");
    let err = match Network::load(&bundle) {
        Ok(_) => panic!("a bad POINTST3R_INT8_KERNEL was accepted"),
        Err(e) => format!("{e:#}"),
    };
    assert!(err.contains("POINTST3R_INT8_KERNEL"), "{err}");
    std::env::remove_var("POINTST3R_INT8_KERNEL");
}
