//! The quantizer on the committed bundle: each variant opens, loads and stays close to fp32
//! on a real frame pair of the bundled clip; the int8 plan keeps no per-run work over weights
//! and uses int8 kernels; the fused int8 ops agree with tract running the standard-ONNX graph.

use std::path::{Path, PathBuf};

use pointst3r::runtime::{optimize, PairOutputs};
use pointst3r::{Bundle, Network};
use pointst3r_quantize::{quantize_bundle, BundleOptions, Precision};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::konst::Const;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

fn clip_frame(i: usize) -> image::RgbImage {
    pointst3r::io::imageio::read_rgb(&root().join(format!("assets/clip/{i:05}.jpg"))).unwrap()
}

fn pair(net: &Network) -> PairOutputs {
    let (w, h) = net.input_size();
    let r =
        |i| image::imageops::resize(&clip_frame(i), w, h, image::imageops::FilterType::Triangle);
    let a = net.encode(&r(0)).unwrap();
    let b = net.encode(&r(8)).unwrap();
    net.decode(&a, &b).unwrap()
}

/// Mean and minimum cosine between per-pixel descriptors.
fn cosines(a: &[f32], b: &[f32], c: usize) -> (f64, f64) {
    let mut sum = 0.0;
    let mut min = f64::MAX;
    let n = a.len() / c;
    for (x, y) in a.chunks_exact(c).zip(b.chunks_exact(c)) {
        let dot: f64 = x
            .iter()
            .zip(y)
            .map(|(p, q)| (*p as f64) * (*q as f64))
            .sum();
        let nx: f64 = x.iter().map(|p| (*p as f64).powi(2)).sum::<f64>().sqrt();
        let ny: f64 = y.iter().map(|p| (*p as f64).powi(2)).sum::<f64>().sqrt();
        let cos = dot / (nx * ny).max(1e-12);
        sum += cos;
        min = min.min(cos);
    }
    (sum / n as f64, min)
}

fn quantized(to: Precision, dir: &Path) -> Bundle {
    let opts = BundleOptions {
        precision: to,
        keep_float: vec![],
        keep_exact: false,
        per_token: true,
        calibration: None,
        name: None,
    };
    let out = dir.join(to.as_str());
    let r = quantize_bundle(&root().join("models/pointst3r-small"), &out, &opts).unwrap();
    eprintln!("{}: {} -> {} bytes", to.as_str(), r.bytes_in, r.bytes_out);
    let ratio = r.bytes_in as f64 / r.bytes_out as f64;
    match to {
        Precision::Fp16 => assert!(ratio > 1.95, "fp16 only {ratio:.2}x smaller"),
        _ => assert!(ratio > 3.5, "{} only {ratio:.2}x smaller", to.as_str()),
    }
    // Nothing is overwritten: a second run into the same folder is refused.
    assert!(quantize_bundle(&root().join("models/pointst3r-small"), &out, &opts).is_err());
    Bundle::open(&out).unwrap()
}

#[test]
fn variants_stay_close_to_fp32() {
    let tmp = tempfile::tempdir().unwrap();
    let fp32 =
        Network::load(&Bundle::open(root().join("models/pointst3r-small")).unwrap()).unwrap();
    let base = pair(&fp32);
    let c = fp32.desc_dim();
    for (to, min_mean) in [
        (Precision::Fp16, 0.99999),
        (Precision::Int8Weights, 0.9999),
        (Precision::Int8, 0.9995),
    ] {
        let b = quantized(to, tmp.path());
        assert_eq!(b.manifest().precision, to.as_str());
        let net = Network::load(&b).unwrap();
        let out = pair(&net);
        let (m1, n1) = cosines(base.desc1(), out.desc1(), c);
        let (m2, n2) = cosines(base.desc2(), out.desc2(), c);
        let vis = base
            .vis1()
            .unwrap()
            .iter()
            .zip(out.vis1().unwrap())
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        eprintln!(
            "{}: desc cosine to fp32 mean {m1:.5}/{m2:.5}, min {n1:.4}/{n2:.4}; vis1 max diff {vis:.4}",
            to.as_str()
        );
        assert!(m1 > min_mean && m2 > min_mean, "{}: {m1} {m2}", to.as_str());
        if to == Precision::Int8 {
            int8_paths_stay_close(&b, &base, c, min_mean);
        }
    }
}

/// The int8 bundle on the real pair with each SIMD kernel path forced (the default above
/// measured and picked one per layer): every path holds the same bound.
fn int8_paths_stay_close(b: &Bundle, base: &PairOutputs, c: usize, min_mean: f64) {
    use pointst3r::runtime::kernels::i8gemm::I8Isa;
    use pointst3r::runtime::ops::int8linear::{Int8Kernel, Int8Policy};
    use pointst3r::runtime::LoadOptions;
    let mut kernels = vec![Int8Kernel::Tract, Int8Kernel::F32];
    kernels.extend(
        [
            I8Isa::Avx2,
            I8Isa::Avx512bw,
            I8Isa::AvxVnni,
            I8Isa::Avx512Vnni,
        ]
        .into_iter()
        .filter(|i| i.available())
        .map(Int8Kernel::Ours),
    );
    for kernel in kernels {
        let opts = LoadOptions {
            int8_kernel: Int8Policy::Force(kernel),
            ..Default::default()
        };
        let out = pair(&Network::load_with(b, opts).unwrap());
        let (m1, n1) = cosines(base.desc1(), out.desc1(), c);
        let (m2, n2) = cosines(base.desc2(), out.desc2(), c);
        eprintln!("int8 {kernel:?}: desc cosine to fp32 mean {m1:.5}/{m2:.5}, min {n1:.4}/{n2:.4}");
        assert!(m1 > min_mean && m2 > min_mean, "{kernel:?}: {m1} {m2}");
    }
}

/// tract's plain loading of a graph (no passes of ours).
fn plain_plan(path: &Path, shapes: &[Vec<usize>]) -> std::sync::Arc<TypedSimplePlan> {
    let mut m = tract_onnx::onnx().model_for_path(path).unwrap();
    for (i, s) in shapes.iter().enumerate() {
        m = m.with_input_fact(i, f32::fact(s.clone()).into()).unwrap();
    }
    m.into_optimized().unwrap().into_runnable().unwrap()
}

/// Every int8 kernel path (forced), against tract running the standard-ONNX graph: no per-run
/// work over weights is left, the path's ops are in the plan, and the encoder's tokens agree.
/// Each path available on this CPU is exercised whatever the CPU (our AVX2 and scalar kernels
/// on an AVX-512 machine too), as the dispatcher may pick any of them elsewhere.
#[test]
fn every_int8_kernel_path_matches_the_standard_graph() {
    use pointst3r::runtime::kernels::i8gemm::I8Isa;
    use pointst3r::runtime::ops::int8linear::{Int8Kernel, Int8Policy};
    let tmp = tempfile::tempdir().unwrap();
    let b = quantized(Precision::Int8, tmp.path());
    let path = b.dir().join("encoder.onnx");
    let shape = vec![1usize, 3, 192, 256];
    let n: usize = shape.iter().product();
    let x: Vec<f32> = (0..n)
        .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
        .collect();
    let x = tract_ndarray::ArrayD::from_shape_vec(shape.clone(), x).unwrap();
    let plain = plain_plan(&path, std::slice::from_ref(&shape));
    let p = plain.run(tvec!(Tensor::from(x.clone()).into())).unwrap();
    let p = p[0].to_plain_array_view::<f32>().unwrap();
    let mut kernels = vec![Int8Kernel::Tract, Int8Kernel::F32];
    for isa in [
        I8Isa::Scalar,
        I8Isa::Avx2,
        I8Isa::Avx512bw,
        I8Isa::AvxVnni,
        I8Isa::Avx512Vnni,
    ] {
        if isa.available() {
            kernels.push(Int8Kernel::Ours(isa));
        } else {
            eprintln!("{isa:?}: not on this CPU, not tested here");
        }
    }
    for kernel in kernels {
        let m = tract_onnx::onnx()
            .model_for_path(&path)
            .unwrap()
            .with_input_fact(0, f32::fact(shape.clone()).into())
            .unwrap();
        let ours = optimize::optimize(m, Int8Policy::Force(kernel)).unwrap();
        // No node but constants computes from constants only: nothing runs over weights per call.
        for n in &ours.nodes {
            if n.op_is::<Const>() || n.inputs.is_empty() {
                continue;
            }
            let all_const = n
                .inputs
                .iter()
                .all(|i| ours.outlet_fact(*i).unwrap().konst.is_some());
            assert!(
                !all_const,
                "{kernel:?}: per-run work over constants left: {n}"
            );
            let op = n.op.name();
            assert!(
                !(op.contains("Dequantize") || op.starts_with("Reduce<Sum")),
                "{kernel:?}: weight-side op left in the plan: {n}"
            );
        }
        let count = |f: &dyn Fn(&TypedNode) -> bool| ours.nodes.iter().filter(|n| f(n)).count();
        let tract_i8 =
            count(&|n| n.op.name() == "OptMatMul" && format!("{:?}", n.op).contains("I32"));
        let dynquant = count(&|n| n.op.name() == "pointst3r.DynQuant");
        let linear = count(&|n| n.op.name() == "pointst3r.Int8Linear");
        match kernel {
            Int8Kernel::Tract => {
                assert!(tract_i8 >= 24, "only {tract_i8} int8 matmuls in the plan");
                assert!(dynquant >= 24 && linear == 0);
                assert!(ours
                    .nodes
                    .iter()
                    .any(|n| n.op.name() == "pointst3r.Rescale"));
            }
            Int8Kernel::F32 => assert_eq!((tract_i8, dynquant, linear), (0, 0, 0)),
            Int8Kernel::Ours(_) => {
                assert!(linear >= 24, "only {linear} Int8Linear ops");
                assert_eq!((tract_i8, dynquant), (0, 0));
            }
        }
        // The plan against tract running the standard ops on the same noise image.
        let ours = ours.into_runnable().unwrap();
        let a = ours.run(tvec!(Tensor::from(x.clone()).into())).unwrap();
        let a = a[0].to_plain_array_view::<f32>().unwrap();
        let (mean, min) = cosines(a.as_slice().unwrap(), p.as_slice().unwrap(), 256);
        eprintln!(
            "{kernel:?}: encoder tokens vs standard ops: cosine mean {mean:.6}, min {min:.5}"
        );
        assert!(
            mean > 0.999 && min > 0.99,
            "{kernel:?}: mean {mean}, min {min}"
        );
    }
}

/// Calibration on a real pair of the bundled clip: the first layers of each graph, each alone
/// in int8, move the descriptors a little and never to nothing; sorted most sensitive first.
#[test]
fn layer_sensitivity_on_a_real_pair() {
    let b = Bundle::open(root().join("models/pointst3r-small")).unwrap();
    let pairs = vec![(clip_frame(0), clip_frame(8))];
    let mut calls = 0;
    let s = pointst3r::calibrate::layer_sensitivity(&b, &pairs, true, 2, &mut |_, _, _| calls += 1)
        .unwrap();
    assert_eq!(s.len(), 4, "{s:?}");
    assert!(calls >= 4);
    assert!(s.iter().any(|l| l.graph == "encoder") && s.iter().any(|l| l.graph == "decoder"));
    for w in s.windows(2) {
        assert!(w[0].cosine <= w[1].cosine, "sorted: {s:?}");
    }
    for l in &s {
        assert!(l.cosine > 0.999 && l.cosine <= 1.0 + 1e-9, "{l:?}");
    }
}

/// Bad requests are refused before anything is written: a source that is not fp32, an output
/// folder that holds files.
#[test]
fn bad_requests_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let opts = BundleOptions {
        precision: Precision::Int8,
        keep_float: vec![],
        keep_exact: false,
        per_token: true,
        calibration: None,
        name: None,
    };
    let out = tmp.path().join("x");
    let err = quantize_bundle(&root().join("models/pointst3r-small-int8"), &out, &opts)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("model.json") && err.contains("precision"),
        "{err}"
    );
    assert!(!out.exists(), "nothing written");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("mine.txt"), "keep me").unwrap();
    let err = quantize_bundle(&root().join("models/pointst3r-small"), &out, &opts)
        .unwrap_err()
        .to_string();
    assert!(err.contains("never overwrites"), "{err}");
    assert_eq!(
        std::fs::read_to_string(out.join("mine.txt")).unwrap(),
        "keep me"
    );
    assert_eq!(std::fs::read_dir(&out).unwrap().count(), 1);
}
