//! The .npz reader on files numpy wrote (tests/fixtures/npz/make_npz.py), and numpy on files
//! our writer wrote.

use std::path::{Path, PathBuf};
use std::process::Command;

use pointst3r::io::npz::{NpzReader, NpzWriter};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/npz")
}

#[test]
fn reads_what_numpy_wrote() {
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("expected.json")).unwrap())
            .unwrap();
    for file in ["numpy_savez.npz", "numpy_savez_compressed.npz"] {
        let mut r = NpzReader::open(fixtures().join(file)).unwrap();
        let arrays = expected["arrays"].as_object().unwrap();
        assert_eq!(r.keys().len(), arrays.len(), "{file}");
        for (key, want) in arrays {
            let shape: Vec<usize> = want["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as usize)
                .collect();
            let a = r.read(key).unwrap();
            assert_eq!(a.shape, shape, "{file} {key}");
            if let Some(bytes) = want.get("bytes") {
                let got = r.read_byte_strings(key).unwrap();
                let want: Vec<Vec<u8>> = bytes
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|b| {
                        b.as_array()
                            .unwrap()
                            .iter()
                            .map(|x| x.as_u64().unwrap() as u8)
                            .collect()
                    })
                    .collect();
                let got: Vec<Vec<u8>> = got.iter().map(|b| b.to_vec()).collect();
                assert_eq!(got, want, "{file} {key}");
                continue;
            }
            assert_eq!(
                a.dtype.descr(),
                want["descr"].as_str().unwrap(),
                "{file} {key}"
            );
            let values: Vec<f64> = want["values"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            let got = a.to_f64().unwrap();
            let got: Vec<f64> = got.iter().copied().collect();
            assert_eq!(got, values, "{file} {key}");
        }
        let e = r.read_bool("f32", 3).unwrap_err().to_string();
        assert!(e.contains(file) && e.contains("`f32`"), "{e}");
    }
}

/// The Python with numpy used to check our files: `POINTST3R_TEST_PYTHON`, else `python3`.
fn python() -> String {
    std::env::var("POINTST3R_TEST_PYTHON").unwrap_or_else(|_| "python3".into())
}

#[test]
fn numpy_reads_what_we_wrote() {
    let dir = tempfile::tempdir().unwrap();
    for compressed in [false, true] {
        let p = dir.path().join(format!("ours_{compressed}.npz"));
        let mut w = if compressed {
            NpzWriter::create(&p).unwrap()
        } else {
            NpzWriter::create_stored(&p).unwrap()
        };
        w.add(
            "a/tracks",
            &[2, 3, 2],
            &(0..12).map(|i| i as f32 * 0.5).collect::<Vec<_>>(),
        )
        .unwrap();
        w.add("occ", &[2, 3], &[true, false, true, false, false, true])
            .unwrap();
        w.add(
            "depth",
            &[2],
            &[half::f16::from_f32(1.5), half::f16::INFINITY],
        )
        .unwrap();
        w.add("ids", &[3], &[1u8, 2, 255]).unwrap();
        w.add("big", &[70000], &vec![3i32; 70000]).unwrap();
        w.add_byte_strings("s", &[b"ab", b"c"]).unwrap();
        w.finish().unwrap();
        let script = r#"
import sys, numpy as np
z = np.load(sys.argv[1])
assert sorted(z.files) == ['a/tracks', 'big', 'depth', 'ids', 'occ', 's'], z.files
assert z['a/tracks'].dtype == np.float32 and z['a/tracks'].shape == (2, 3, 2)
assert (z['a/tracks'].ravel() == np.arange(12) * 0.5).all()
assert z['occ'].dtype == np.bool_ and z['occ'].tolist() == [[True, False, True], [False, False, True]]
assert z['depth'].dtype == np.float16 and z['depth'][0] == 1.5 and np.isinf(z['depth'][1])
assert z['ids'].dtype == np.uint8 and z['ids'].tolist() == [1, 2, 255]
assert z['big'].dtype == np.int32 and (z['big'] == 3).all() and z['big'].shape == (70000,)
assert z['s'].tolist() == [b'ab', b'c']
print('ok')
"#;
        let out = Command::new(python())
            .arg("-c")
            .arg(script)
            .arg(&p)
            .output()
            .expect("python3 with numpy is needed for this test (set POINTST3R_TEST_PYTHON)");
        assert!(
            out.status.success() && String::from_utf8_lossy(&out.stdout).trim() == "ok",
            "numpy could not read {}: {}",
            p.display(),
            String::from_utf8_lossy(&out.stderr)
        );
    }
}
