//! ONNX reading and writing on real files: the committed bundle's graphs (written by
//! torch.onnx with external data) round-trip exactly; corrupt inputs are refused with the file
//! and field named.

use std::path::{Path, PathBuf};

use pointst3r_quantize::onnx_io;
use pointst3r_quantize::passes::{quantize_model, GraphOptions};
use pointst3r_quantize::Precision;

fn bundle() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/pointst3r-small")
}

#[test]
fn torch_exported_graph_round_trips() {
    let src = bundle().join("encoder.onnx");
    let a = onnx_io::load(&src).unwrap();
    let g = a.graph.as_ref().unwrap();
    assert!(
        g.initializer.iter().all(|t| t.external_data.is_empty()),
        "inlined"
    );
    let weights: usize = g.initializer.iter().map(|t| t.raw_data.len()).sum();
    assert!(weights > 10_000_000, "{weights} bytes of weights");
    let tmp = tempfile::tempdir().unwrap();
    let files = onnx_io::save(&a, tmp.path(), "encoder").unwrap();
    assert_eq!(files, ["encoder.onnx", "encoder.onnx.data"]);
    let b = onnx_io::load(&tmp.path().join("encoder.onnx")).unwrap();
    assert_eq!(a, b, "save + load is the identity");
    // Never overwrites.
    let err = onnx_io::save(&a, tmp.path(), "encoder")
        .unwrap_err()
        .to_string();
    assert!(err.contains("encoder.onnx"), "{err}");
}

#[test]
fn corrupt_files_are_refused_with_their_names() {
    let tmp = tempfile::tempdir().unwrap();
    // Truncated protobuf.
    let bytes = std::fs::read(bundle().join("encoder.onnx")).unwrap();
    let bad = tmp.path().join("cut.onnx");
    std::fs::write(&bad, &bytes[..bytes.len() / 3]).unwrap();
    let err = onnx_io::load(&bad).unwrap_err().to_string();
    assert!(
        err.contains("cut.onnx") && err.contains("not an ONNX model"),
        "{err}"
    );
    // External data shorter than the initialisers need.
    std::fs::write(tmp.path().join("encoder.onnx"), &bytes).unwrap();
    std::fs::write(tmp.path().join("encoder.onnx.data"), [0u8; 100]).unwrap();
    let err = onnx_io::load(&tmp.path().join("encoder.onnx"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("encoder.onnx.data") && err.contains("wants bytes"),
        "{err}"
    );
    // Missing external data file.
    std::fs::remove_file(tmp.path().join("encoder.onnx.data")).unwrap();
    let err = onnx_io::load(&tmp.path().join("encoder.onnx"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("encoder.onnx.data"), "{err}");
}

#[test]
fn int8_pass_reports_every_weighted_layer() {
    let mut m = onnx_io::load(&bundle().join("decoder.onnx")).unwrap();
    let opts = GraphOptions {
        precision: Precision::Int8,
        keep_float: vec!["dec_blocks.0/".into()],
        keep_exact: false,
        per_token: true,
    };
    let layers = quantize_model(&mut m, &opts).unwrap();
    let kept: Vec<_> = layers.iter().filter(|l| l.precision == "fp32").collect();
    assert!(!kept.is_empty() && kept.iter().all(|l| l.node.contains("dec_blocks.0/")));
    assert!(layers.iter().filter(|l| l.precision == "int8").count() > 80);
    // The rewritten graph holds MatMulInteger nodes and no f32 copy of a quantised weight.
    let g = m.graph.as_ref().unwrap();
    assert!(g.node.iter().any(|n| n.op_type == "MatMulInteger"));
    let names: std::collections::HashSet<&str> =
        g.initializer.iter().map(|t| t.name.as_str()).collect();
    for n in g.node.iter().filter(|n| n.op_type == "MatMul") {
        if let Some(w) = n.input.get(1) {
            if names.contains(w.as_str()) {
                assert!(
                    n.name.contains("dec_blocks.0/"),
                    "f32 MatMul weight left on {}",
                    n.name
                );
            }
        }
    }
}
