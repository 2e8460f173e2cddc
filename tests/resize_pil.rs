//! Our resize equals Pillow's `resize(.., Image.LANCZOS)` byte for byte (fixtures written by
//! tests/fixtures/resize/make_resize.py with the pinned Pillow).

use std::path::Path;

use pointst3r::runtime::resize::resize_lanczos_pil;

#[test]
fn lanczos_equals_pillow() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/resize");
    let input = image::open(dir.join("input.png")).unwrap().to_rgb8();
    let mut checked = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        let name = p.file_name().unwrap().to_str().unwrap().to_string();
        let Some(size) = name
            .strip_prefix("out_")
            .and_then(|s| s.strip_suffix(".png"))
        else {
            continue;
        };
        let (w, h) = size.split_once('x').unwrap();
        let (w, h): (u32, u32) = (w.parse().unwrap(), h.parse().unwrap());
        let want = image::open(&p).unwrap().to_rgb8();
        let got = resize_lanczos_pil(&input, w, h);
        let diff = got
            .as_raw()
            .iter()
            .zip(want.as_raw())
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(diff, 0, "{name}: {diff} bytes differ from Pillow");
        checked += 1;
    }
    assert_eq!(checked, 6);
}
