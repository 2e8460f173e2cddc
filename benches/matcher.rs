//! Matcher throughput on the real shapes: a 512x384 and a 256x192 map of 24-d descriptors,
//! 1 to 1024 queries, every kernel this CPU has (the scalar one is the naive baseline), and a
//! streaming read of the same bytes as the machine's memory-bandwidth reference.
//!
//! `cargo bench --bench matcher`; the "GiB/s" criterion prints for a matcher run counts the
//! map bytes it streams (once per block of 8 queries): compare with `stream/read`.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use pointst3r::matcher::{DescMap, Isa, Matcher, BLOCK};

fn map_data(c: usize, h: usize, w: usize) -> Vec<f32> {
    let mut s = 12345u64;
    (0..c * h * w)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect()
}

fn bench(cr: &mut Criterion) {
    let c = 24;
    for &(w, h) in &[(512usize, 384usize), (256, 192)] {
        let data = map_data(c, h, w);
        let map = DescMap::new(&data, c, h, w).unwrap();
        let bytes = (data.len() * 4) as u64;
        let mut g = cr.benchmark_group(format!("matcher/{w}x{h}"));
        g.sample_size(10);
        for isa in Isa::supported() {
            for &n in &[1usize, 8, 64, 256, 1024] {
                if isa == Isa::Scalar && n > 64 {
                    continue;
                }
                let mut m = Matcher::with_isa(n, c, 1, isa).unwrap();
                for i in 0..n {
                    let (x, y) = ((i * 37) % w, (i * 11) % h);
                    let mut q = vec![0.0; c];
                    map.sample(x as f32, y as f32, &mut q).unwrap();
                    m.query_mut(i).copy_from_slice(&q);
                }
                g.throughput(Throughput::Bytes(bytes * n.div_ceil(BLOCK) as u64));
                g.bench_with_input(BenchmarkId::new(isa.name(), n), &n, |b, &n| {
                    b.iter(|| m.top_k(&map, n).unwrap()[0].index)
                });
            }
        }
        g.finish();
    }
    // Memory bandwidth reference: sum a buffer much larger than the last-level cache.
    let big = vec![1.0f32; 64 << 20];
    let mut g = cr.benchmark_group("stream");
    g.sample_size(10);
    g.throughput(Throughput::Bytes((big.len() * 4) as u64));
    g.bench_function("read", |b| {
        b.iter(|| {
            let mut acc = [0.0f32; 16];
            for ch in big.chunks_exact(16) {
                for (a, v) in acc.iter_mut().zip(ch) {
                    *a += v;
                }
            }
            acc.iter().sum::<f32>()
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
