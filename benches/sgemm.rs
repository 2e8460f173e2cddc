//! f32 matrix products on the full network's shapes (768 tokens) and the small model's (192):
//! our kernel (`pointst3r::runtime::kernels::sgemm`, swapped in by `runtime::ops::matmul`) against tract's own plan for the same one-node
//! model, in the same run. Criterion's "GiB/s" column is not used: read the elements/s as
//! multiply-adds per second (throughput = m * k * n).
//!
//! Group `attention`: one attention block's heads (`softmax(Q K^T / 8) V`, 64-wide heads, the
//! decoder's 12 and the small model's 2 at 192 tokens) three ways: tract alone, our products
//! unfused, and fused (`pointst3r::runtime::ops::attention`). Elements/s are multiply-adds of the
//! two products.
//!
//! Group `int8`: a quantised layer's product three ways on the same shape, as plain calls:
//! our f32 kernel on the dequantised weights (`f32`), our int8 kernels (`pointst3r::runtime::
//! i8gemm`, each one this CPU has: `avx512bw`, `avx2`) on already-quantised activations
//! (`i8-*`), and the whole `Int8Linear` op (activation quantisation + int8 product + rescale,
//! `op-*`). Elements/s are multiply-adds.
//!
//! Group `blocking`: our kernel alone (`sgemm_packed`) on the small model's shapes with each
//! K-block (`kc` 128: the default where the L1 is 32 KiB; 256: AVX-512 CPUs, 48 KiB), so the
//! choice in `kernels::sgemm::kc_for` is measured on the CPU at hand.
//!
//! `cargo bench --bench sgemm -- --warm-up-time 1 --measurement-time 3`

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use pointst3r::runtime::ops::attention::fuse_attention;
use pointst3r::runtime::ops::matmul::swap_matmuls;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::axes::AxesMapping;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::math;
use tract_onnx::tract_core::ops::nn::{Softmax, SoftmaxKind};

fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_add(12345);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect()
}

/// `x [1, m, k] . W [k, n] + b`, as an ONNX Linear reaches tract's codegen.
fn linear(m: usize, k: usize, n: usize) -> TractResult<TypedModel> {
    let mut model = TypedModel::default();
    let x = model.add_source("x", f32::fact([1, m, k]))?;
    let w = model.add_const("w", tensor1(&noise(k * n, 1)).into_shape(&[k, n])?)?;
    let b = model.add_const("b", tensor1(&noise(n, 2)).into_shape(&[1, 1, n])?)?;
    let axes: AxesMapping = "bmk,kn->bmn".parse()?;
    let y = model.wire_node("mm", EinSum::new(axes, f32::datum_type()), &[x, w])?[0];
    let z = model.wire_node("add", tract_onnx::tract_core::ops::math::add(), &[y, b])?[0];
    model.select_output_outlets(&[z])?;
    Ok(model)
}

fn bench(cr: &mut Criterion) {
    let shapes = [
        (768usize, 1024usize, 4096usize),
        (768, 4096, 1024),
        (768, 1024, 3072),
        (192, 256, 1024),
        (192, 288, 384),
    ];
    let mut g = cr.benchmark_group("sgemm");
    g.sample_size(10);
    for &(m, k, n) in &shapes {
        g.throughput(Throughput::Elements((m * k * n) as u64));
        let x = tensor1(&noise(m * k, 3)).into_shape(&[1, m, k]).unwrap();
        let theirs = linear(m, k, n)
            .unwrap()
            .into_optimized()
            .unwrap()
            .into_runnable()
            .unwrap();
        let mut ours = linear(m, k, n).unwrap();
        let swapped = swap_matmuls(&mut ours).unwrap();
        let ours = ours.into_optimized().unwrap().into_runnable().unwrap();
        let id = format!("{m}x{k}x{n}");
        g.bench_with_input(BenchmarkId::new("tract", &id), &x, |b, x| {
            b.iter(|| theirs.run(tvec!(x.clone().into_tvalue())).unwrap())
        });
        if swapped > 0 {
            g.bench_with_input(BenchmarkId::new("pointst3r", &id), &x, |b, x| {
                b.iter(|| ours.run(tvec!(x.clone().into_tvalue())).unwrap())
            });
        }
    }
    g.finish();
}

/// One attention block as the network's graph has it after declutter: q, k, v `[t, h, d]`.
fn attention(t: usize, h: usize, d: usize) -> TractResult<TypedModel> {
    let mut m = TypedModel::default();
    let fact = f32::fact([t, h, d]);
    let q = m.add_source("q", fact.clone())?;
    let k = m.add_source("k", fact.clone())?;
    let v = m.add_source("v", fact)?;
    let qk: AxesMapping = "mhd,thd->hmt".parse()?;
    let s = m.wire_node("qk", EinSum::new(qk, f32::datum_type()), &[q, k])?[0];
    let c = m.add_const("c", tensor3(&[[[1.0 / (d as f32).sqrt()]]]))?;
    let s = m.wire_node("scale", math::mul(), &[s, c])?[0];
    let sm = Softmax::new(tvec![2], None, SoftmaxKind::Softmax);
    let p = m.wire_node("softmax", sm, &[s])?[0];
    let av: AxesMapping = "hmt,thd->mhd".parse()?;
    let y = m.wire_node("av", EinSum::new(av, f32::datum_type()), &[p, v])?[0];
    m.select_output_outlets(&[y])?;
    Ok(m)
}

fn bench_attention(cr: &mut Criterion) {
    let mut g = cr.benchmark_group("attention");
    g.sample_size(10);
    for &(t, h, d) in &[(768usize, 12usize, 64usize), (192, 2, 64)] {
        g.throughput(Throughput::Elements((2 * h * t * t * d) as u64));
        let x = |seed| {
            tensor1(&noise(t * h * d, seed))
                .into_shape(&[t, h, d])
                .unwrap()
                .into_tvalue()
        };
        let inputs = tvec![x(4), x(5), x(6)];
        let id = format!("{t}x{h}x{d}");
        let plans = [
            ("tract", false, false),
            ("ours-unfused", true, false),
            ("ours-fused", true, true),
        ];
        for (name, swap, fuse) in plans {
            let mut m = attention(t, h, d).unwrap();
            if swap && swap_matmuls(&mut m).unwrap() == 0 {
                continue;
            }
            if fuse && fuse_attention(&mut m).unwrap() == 0 {
                continue;
            }
            let plan = m.into_optimized().unwrap().into_runnable().unwrap();
            g.bench_with_input(BenchmarkId::new(name, &id), &inputs, |b, i| {
                b.iter(|| plan.run(i.clone()).unwrap())
            });
        }
    }
    g.finish();
}

fn bench_int8(cr: &mut Criterion) {
    use pointst3r::runtime::kernels::i8gemm::{gemm_i8, I8Isa, PackedI8};
    use pointst3r::runtime::kernels::sgemm::{sgemm_packed, Isa, PackedB};
    use pointst3r::runtime::ops::int8linear::Int8Linear;
    let mut g = cr.benchmark_group("int8");
    g.sample_size(10);
    let shapes = [
        (192usize, 128usize, 128usize),
        (192, 288, 384),
        (192, 256, 768),
        (192, 1024, 256),
        (768, 1024, 4096),
    ];
    for &(m, k, n) in &shapes {
        g.throughput(Throughput::Elements((m * k * n) as u64));
        let id = format!("{m}x{k}x{n}");
        let x = noise(m * k, 7);
        let w8: Vec<i8> = noise(k * n, 8).iter().map(|v| (v * 254.0) as i8).collect();
        let ws: Vec<f32> = vec![0.01; n];
        let wf: Vec<f32> = w8.iter().map(|&v| f32::from(v) * 0.01).collect();
        let mut y = vec![0f32; m * n];
        // our f32 kernel on the dequantised weights, where it runs (AVX-512, AVX2 + FMA): the
        // line the int8 kernels must beat
        let fisa = Isa::detect();
        if matches!(fisa, Isa::Avx512 | Isa::Avx2) {
            let pb = PackedB::new(&wf, k, n);
            let mut scratch = Vec::new();
            g.bench_function(BenchmarkId::new(format!("f32-{}", fisa.name()), &id), |b| {
                b.iter(|| sgemm_packed(fisa, &x, &pb, &mut y, m, &mut scratch))
            });
        }
        let q: Vec<i8> = x.iter().map(|v| (v * 254.0) as i8).collect();
        let scales = vec![0.004; m];
        for isa in [
            I8Isa::Avx512Vnni,
            I8Isa::Avx512bw,
            I8Isa::AvxVnni,
            I8Isa::Avx2,
        ] {
            if !isa.available() {
                continue;
            }
            let pw = std::sync::Arc::new(PackedI8::new(isa, &w8, (k, n, n), &ws, None));
            let mut scratch = Vec::new();
            g.bench_function(BenchmarkId::new(format!("i8-{}", isa.name()), &id), |b| {
                b.iter(|| gemm_i8(&q, m, &pw, &scales, &mut y, &mut scratch))
            });
            let op = Int8Linear {
                per_token: true,
                w: pw.clone(),
            };
            g.bench_function(BenchmarkId::new(format!("op-{}", isa.name()), &id), |b| {
                b.iter(|| op.compute(&x, &mut y))
            });
        }
    }
    g.finish();
}

fn bench_blocking(cr: &mut Criterion) {
    use pointst3r::runtime::kernels::sgemm::{sgemm_packed, Isa, PackedB};
    let isa = Isa::detect();
    let mut g = cr.benchmark_group("blocking");
    g.sample_size(20);
    for &(m, k, n) in &[
        (192usize, 256usize, 1024usize),
        (192, 1024, 256),
        (192, 288, 384),
    ] {
        g.throughput(Throughput::Elements((m * k * n) as u64));
        let a = noise(m * k, 5);
        let b = noise(k * n, 6);
        let mut c = vec![0f32; m * n];
        let mut scratch = Vec::new();
        for kc in [96usize, 128, 256] {
            let pb = PackedB::with_kc(&b, k, n, kc);
            let id = format!("{m}x{k}x{n}");
            g.bench_function(
                BenchmarkId::new(format!("{}-kc{kc}", isa.name()), &id),
                |bch| bch.iter(|| sgemm_packed(isa, &a, &pb, &mut c, m, &mut scratch)),
            );
        }
    }
    g.finish();
}

criterion_group!(benches, bench, bench_attention, bench_int8, bench_blocking);
criterion_main!(benches);
