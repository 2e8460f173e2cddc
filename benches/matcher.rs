//! Matcher throughput on the real shapes: a 512x384 and a 256x192 map of 24-d descriptors,
//! 1 to 1024 queries, every kernel this CPU has (the scalar one is the naive baseline), and a
//! streaming read of the same bytes as the machine's memory-bandwidth reference.
//!
//! Group `decode`: what `--decode viterbi` adds per target frame at 256x192 and 256 queries
//! (a 16 x 16 grid), on real cosine maps (the committed model on two frames of the README
//! clip), as the tracker runs it: the argmax path's top-1 (`Matcher::top_k`), the whole maps
//! alone (`Matcher::score_maps`, 32 blocks of 8 queries into one reused buffer), and the maps
//! with the non-maximum-suppressed peak search of each (`tracker::decode::peaks`, the
//! definition, and `PeakSearch::find_with_columns`, the tracker's, from the column maxima the
//! maps kernel writes beside the maps, which gives the same peaks; k = 48, the decoder's
//! default), and that search alone on every query's map (`peak_search_only`).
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

fn bench_decode(cr: &mut Criterion) {
    use pointst3r::tracker::decode::{peaks, PeakSearch};
    use pointst3r::{Bundle, Network};
    let root = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dir = root.join("models/pointst3r-small");
    let Ok(bundle) = Bundle::open(&dir) else {
        eprintln!("decode bench SKIPPED: no bundle at {}", dir.display());
        return;
    };
    // Real cosine maps: the committed model on two frames of the README clip, 4 frames apart.
    let net = Network::load(&bundle).unwrap();
    let load = |i: u32| {
        image::open(root.join(format!("assets/clip/{i:05}.jpg")))
            .unwrap()
            .to_rgb8()
    };
    let (f1, f2) = (load(0), load(4));
    let out = net
        .decode(&net.encode(&f1).unwrap(), &net.encode(&f2).unwrap())
        .unwrap();
    let (w, h) = net.input_size();
    let (w, h) = (w as usize, h as usize);
    let c = net.desc_dim();
    let planar = |d: &[f32]| -> Vec<f32> {
        if net.planar() {
            d.to_vec()
        } else {
            (0..c * h * w)
                .map(|i| d[(i % (h * w)) * c + i / (h * w)])
                .collect()
        }
    };
    let (d1, d2) = (planar(out.desc1()), planar(out.desc2()));
    let (map1, map2) = (
        DescMap::new(&d1, c, h, w).unwrap(),
        DescMap::new(&d2, c, h, w).unwrap(),
    );
    // As the tracker searches: the decoder's default number of candidates.
    let (n, k) = (
        256usize,
        pointst3r::tracker::decode::ViterbiParams::default().k,
    );
    let mut m = Matcher::new(n, c, 1).unwrap();
    for i in 0..n {
        // a 16 x 16 grid of queries over the frame
        let (x, y) = ((i % 16) * w / 16 + w / 32, (i / 16) * h / 16 + h / 32);
        map1.sample(x as f32, y as f32, m.query_mut(i)).unwrap();
    }
    m.normalise(n).unwrap();
    let hw = w * h;
    // As the tracker runs them: each block's 8 maps into one reused buffer (1.5 MB), then
    // their peaks; beside the argmax path's top-1 on the same queries, so the difference is
    // what the Viterbi decoder adds to a pair's matching.
    let mut maps = vec![0f32; BLOCK * hw];
    // Beside each block's maps, their column maxima per band (the peak search's first pass).
    let per_query = h.div_ceil(pointst3r::matcher::MAP_BAND) * w;
    let mut cols = vec![0f32; BLOCK * per_query];
    let mut out = Vec::with_capacity(k);
    let mut search = PeakSearch::new(w, h);
    let mut fast = Vec::with_capacity(k);
    // The search gives the definition's peaks (checked on every map here).
    for b0 in (0..n).step_by(BLOCK) {
        m.score_maps(&map2, b0, BLOCK, &mut maps, &mut cols)
            .unwrap();
        for q in 0..BLOCK {
            let s = &maps[q * hw..(q + 1) * hw];
            peaks(s, w, h, k, &mut out);
            search.find(s, w, h, k, &mut fast);
            assert_eq!(out, fast, "query {}", b0 + q);
            let c = &cols[q * per_query..(q + 1) * per_query];
            search.find_with_columns(s, c, w, h, k, &mut fast);
            assert_eq!(out, fast, "query {} (given columns)", b0 + q);
        }
    }
    // Every query's map and column maxima at once, for the search on its own.
    let mut all_maps = vec![0f32; n * hw];
    let mut all_cols = vec![0f32; n * per_query];
    for b0 in (0..n).step_by(BLOCK) {
        m.score_maps(
            &map2,
            b0,
            BLOCK,
            &mut all_maps[b0 * hw..(b0 + BLOCK) * hw],
            &mut all_cols[b0 * per_query..(b0 + BLOCK) * per_query],
        )
        .unwrap();
    }
    let mut g = cr.benchmark_group("decode");
    g.sample_size(10);
    g.bench_function("peak_search_only/256q", |b| {
        b.iter(|| {
            let mut total = 0;
            for q in 0..n {
                let s = &all_maps[q * hw..(q + 1) * hw];
                let c = &all_cols[q * per_query..(q + 1) * per_query];
                search.find_with_columns(s, c, w, h, k, &mut fast);
                total += fast.len();
            }
            total
        })
    });
    g.bench_function("argmax_top1/256q", |b| {
        b.iter(|| m.top_k(&map2, n).unwrap()[0].index)
    });
    g.bench_function("score_maps/256q", |b| {
        b.iter(|| {
            for b0 in (0..n).step_by(BLOCK) {
                m.score_maps(&map2, b0, BLOCK, &mut maps, &mut cols)
                    .unwrap();
            }
        })
    });
    for (name, fast_search) in [("maps+peaks/256q", false), ("maps+peak_search/256q", true)] {
        g.bench_function(name, |b| {
            b.iter(|| {
                let mut total = 0;
                for b0 in (0..n).step_by(BLOCK) {
                    m.score_maps(&map2, b0, BLOCK, &mut maps, &mut cols)
                        .unwrap();
                    for q in 0..BLOCK {
                        let s = &maps[q * hw..(q + 1) * hw];
                        if fast_search {
                            let c = &cols[q * per_query..(q + 1) * per_query];
                            search.find_with_columns(s, c, w, h, k, &mut fast);
                            total += fast.len();
                        } else {
                            peaks(s, w, h, k, &mut out);
                            total += out.len();
                        }
                    }
                }
                total
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench, bench_decode);
criterion_main!(benches);
