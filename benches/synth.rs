//! Synthetic-scene generator throughput: one `val`-preset video rendered in memory
//! (48 frames at 512x384, 2x2 supersampling, 256 tracks) and one `train`-preset video, on
//! all the cores rayon finds. Videos/minute = 60 s / the reported time per video.
//!
//! `cargo bench --bench synth`. A full run with file writing (PNG + npz), which also prints
//! videos/minute, is `pointst3r synth --preset val --out DIR`.

use criterion::{criterion_group, criterion_main, Criterion};
use pointst3r::synth::{render_video, SynthConfig};

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("synth");
    g.sample_size(10);
    for preset in ["val", "train"] {
        let cfg = SynthConfig::preset(preset).unwrap();
        let start = std::time::Instant::now();
        let v = render_video(&cfg, 0).unwrap();
        let s = start.elapsed().as_secs_f64();
        eprintln!(
            "synth/{preset}: one video ({} frames {}x{}, {} tracks) in {s:.2} s = {:.1} videos/minute on {} threads",
            v.num_frames(),
            cfg.width,
            cfg.height,
            v.num_tracks(),
            60.0 / s,
            rayon::current_num_threads()
        );
        let mut i = 0;
        g.bench_function(format!("render_video/{preset}"), |b| {
            b.iter(|| {
                i += 1;
                render_video(&cfg, i % 4).unwrap()
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
