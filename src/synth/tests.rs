//! Tests of the generator: exact occlusion on constructed scenes, determinism, config errors,
//! the statistics of the tracks.

use super::math::{v3, M3, V3};
use super::render::{cast, frame_state};
use super::rng::Rng;
use super::scene::{quad, solid, Appearance, CameraPath, ObjectMotion, Primitive, Scene, Shape};
use super::texture;
use super::tracks::observe;
use super::*;

fn tiny_cfg() -> SynthConfig {
    SynthConfig {
        videos: 2,
        frames: 6,
        width: 64,
        height: 48,
        tracks: 40,
        objects: (2, 4),
        seed: 42,
        preset: None,
        supersample: 1,
        ..SynthConfig::default()
    }
}

fn look() -> Appearance {
    Appearance {
        light: v3(0.0, -1.0, -0.5).normalized(),
        light_rate: 0.0,
        ambient: 0.5,
        diffuse: 0.5,
        gain: 1.0,
        tint: [1.0; 3],
        drift_amp: 0.0,
        drift_freq: 0.0,
        drift_phase: 0.0,
        noise: 0.0,
    }
}

fn prim(shape: Shape, owner: usize, local: (super::math::Affine, V3)) -> Primitive {
    Primitive {
        shape,
        owner,
        local: local.0,
        ext: local.1,
        texture: 0,
        tpm: 50.0,
        uv_offset: (0.0, 0.0),
        wraps: 1.0,
    }
}

/// A camera at the origin looking down +z, a back wall at z = 10, and the given extra
/// primitives and objects.
fn constructed(extra: Vec<Primitive>, objects: Vec<ObjectMotion>, frames: usize) -> Scene {
    let mut rng = Rng::new(1);
    let (ex, ey) = (v3(1.0, 0.0, 0.0), v3(0.0, 1.0, 0.0));
    let mut prims = vec![prim(
        Shape::Quad,
        0,
        quad(v3(0.0, 0.0, 10.0), ex, ey, 50.0, 50.0),
    )];
    prims.extend(extra);
    Scene {
        width: 64,
        height: 48,
        frames,
        k: [50.0, 50.0, 32.0, 24.0],
        prims,
        objects,
        camera: CameraPath::fixed(V3::default(), V3::default()),
        textures: vec![texture::procedural(&mut rng)],
        look: look(),
    }
}

#[test]
fn synth_occlusion_plane_in_front_hides_point() {
    let (ex, ey) = (v3(1.0, 0.0, 0.0), v3(0.0, 1.0, 0.0));
    // a 1 m card at z = 5 in front of the wall's centre
    let sc = constructed(
        vec![prim(
            Shape::Quad,
            0,
            quad(v3(0.0, 0.0, 5.0), ex, ey, 0.5, 0.5),
        )],
        vec![],
        1,
    );
    let fs = frame_state(&sc, 0);
    // wall point behind the card: occluded, in frame
    let s = observe(&sc, &fs, v3(0.1, 0.1, 10.0));
    assert!(s.occluded && !s.out_of_frame, "{s:?}");
    assert!((s.x - (32.0 + 50.0 * 0.01)).abs() < 1e-9 && (s.z - 10.0).abs() < 1e-12);
    // wall point beside the card: visible
    let s = observe(&sc, &fs, v3(3.0, 0.0, 10.0));
    assert!(!s.occluded, "{s:?}");
    // point on the card itself (nearest surface): visible
    let s = observe(&sc, &fs, v3(0.2, -0.3, 5.0));
    assert!(!s.occluded, "{s:?}");
    // just off the card's edge the wall is visible again (the ray misses the card)
    let s = observe(&sc, &fs, v3(0.5 * 2.0 + 0.01, 0.0, 10.0));
    assert!(!s.occluded, "{s:?}");
    // depth and id through a pixel centre agree with the constructed geometry
    let hit = cast(&sc, &fs, 32.5, 24.5).unwrap();
    assert!((hit.tau - 5.0).abs() < 1e-12);
}

#[test]
fn synth_occlusion_out_of_frame_and_behind_camera() {
    let sc = constructed(vec![], vec![], 1);
    let fs = frame_state(&sc, 0);
    // beside the view: x = 32 + 50 * 8/10 = 72 >= 64
    let s = observe(&sc, &fs, v3(8.0, 0.0, 10.0));
    assert!(s.out_of_frame && s.occluded && s.x.is_finite());
    // the right edge: x = 64 exactly is outside ([0, W) convention), just left of it inside
    let s = observe(&sc, &fs, v3(6.4, 0.0, 10.0));
    assert!(s.out_of_frame, "{s:?}");
    let s = observe(&sc, &fs, v3(6.39, 0.0, 10.0));
    assert!(!s.out_of_frame && !s.occluded, "{s:?}");
    // behind the camera: out of frame, coordinates still finite
    let s = observe(&sc, &fs, v3(0.3, 0.2, -4.0));
    assert!(s.out_of_frame && s.occluded && s.x.is_finite() && s.y.is_finite());
}

#[test]
fn synth_occlusion_back_side_of_objects() {
    // a unit sphere at z = 5 and a box at x = 2, both moving objects (not moving)
    let sph = prim(
        Shape::Sphere,
        1,
        solid(V3::default(), M3::IDENTITY, v3(1.0, 1.0, 1.0)),
    );
    let bx = prim(
        Shape::Box,
        2,
        solid(V3::default(), M3::IDENTITY, v3(0.5, 0.5, 0.5)),
    );
    let sc = constructed(
        vec![sph, bx],
        vec![
            ObjectMotion::fixed(v3(0.0, 0.0, 5.0)),
            ObjectMotion::fixed(v3(2.0, 0.0, 6.0)),
        ],
        1,
    );
    let fs = frame_state(&sc, 0);
    // front of the sphere: visible; back: occluded by the front
    assert!(!observe(&sc, &fs, v3(0.0, 0.0, 4.0)).occluded);
    assert!(observe(&sc, &fs, v3(0.0, 0.0, 6.0)).occluded);
    let d = v3(0.3, -0.4, 0.0);
    let front = v3(0.0, 0.0, 5.0) + v3(d.x, d.y, -(1.0 - d.dot(d)).sqrt());
    let back = v3(0.0, 0.0, 5.0) + v3(d.x, d.y, (1.0 - d.dot(d)).sqrt());
    assert!(!observe(&sc, &fs, front).occluded);
    assert!(observe(&sc, &fs, back).occluded);
    // box: front face visible, back face occluded
    assert!(!observe(&sc, &fs, v3(2.1, 0.1, 5.5)).occluded);
    assert!(observe(&sc, &fs, v3(2.1, 0.1, 6.5)).occluded);
    // the sphere hides the wall behind it
    assert!(observe(&sc, &fs, v3(0.0, 0.0, 10.0)).occluded);
    let hit = cast(&sc, &fs, 32.0, 24.0).unwrap();
    assert_eq!(sc.prims[hit.prim].owner, 1);
    assert!((hit.tau - 4.0).abs() < 1e-12);
}

#[test]
fn synth_occlusion_moving_object_passes_in_front() {
    // a card sweeping in x across the view in front of a static wall point
    let (ex, ey) = (v3(1.0, 0.0, 0.0), v3(0.0, 1.0, 0.0));
    let card = prim(Shape::Quad, 1, quad(V3::default(), ex, ey, 0.5, 0.5));
    let mut m = ObjectMotion::fixed(v3(-3.0, 0.0, 5.0));
    m.vel = v3(6.0 * super::scene::FPS / 10.0, 0.0, 0.0); // -3 m to +3 m over 10 frames
    let sc = constructed(vec![card], vec![m], 11);
    let p = v3(0.0, 0.0, 10.0);
    let occ: Vec<bool> = (0..11)
        .map(|t| observe(&sc, &frame_state(&sc, t), p).occluded)
        .collect();
    // the card (half width 0.5, at half the wall's depth it covers |x_wall| < 1) is in front
    // at frame 5 (x = 0) only: frames 4 and 6 have it at x = -/+0.6
    assert_eq!(
        occ,
        vec![false, false, false, false, false, true, false, false, false, false, false]
    );
    // a point on the card moves with it and stays visible
    let v = render_scene(
        &sc,
        &SynthConfig {
            tracks: 1,
            ..tiny_cfg()
        },
        0,
    )
    .unwrap();
    assert_eq!(v.tracks_2d.shape(), &[1, 11, 2]);
}

#[test]
fn synth_object_leaves_the_frame_and_comes_back() {
    // a sphere oscillating in x with a 4 m amplitude at 5 m depth (the view spans +-3.2 m)
    let sph = prim(
        Shape::Sphere,
        1,
        solid(V3::default(), M3::IDENTITY, v3(0.3, 0.3, 0.3)),
    );
    let mut m = ObjectMotion::fixed(v3(0.0, 0.0, 5.0));
    m.amp = v3(4.0, 0.0, 0.0);
    m.omega = v3(std::f64::consts::TAU * super::scene::FPS / 20.0, 0.0, 0.0); // 20-frame period
    let sc = constructed(vec![sph], vec![m], 21);
    let front = v3(0.0, 0.0, -0.3); // object space: the point facing the camera
    let seen: Vec<_> = (0..21)
        .map(|t| {
            let fs = frame_state(&sc, t);
            observe(&sc, &fs, fs.poses[1].apply(front))
        })
        .collect();
    let out: Vec<bool> = seen.iter().map(|s| s.out_of_frame).collect();
    assert!(
        !out[0] && out[5] && !out[10] && out[15] && !out[20],
        "{out:?}"
    );
    assert!(seen.iter().all(|s| s.occluded == s.out_of_frame));
    assert!(seen.iter().all(|s| s.x.is_finite() && s.y.is_finite()));
}

#[test]
fn synth_tiny_frames_and_no_objects() {
    let cfg = SynthConfig {
        width: 16,
        height: 16,
        frames: 2,
        tracks: 3,
        objects: (0, 0),
        ..tiny_cfg()
    };
    let v = render_video(&cfg, 0).unwrap();
    assert_eq!(v.object_poses.shape(), &[2, 1, 4, 4]);
    assert!(v.dynamic.iter().all(|&d| !d));
    assert_eq!(v.frames[0].dimensions(), (16, 16));
}

#[test]
fn synth_render_video_tracks_are_consistent() {
    let cfg = tiny_cfg();
    let v = render_video(&cfg, 0).unwrap();
    let (n, t) = (v.num_tracks(), v.num_frames());
    assert_eq!((n, t), (40, 6));
    assert_eq!(v.depth.shape(), &[6, 48, 64]);
    assert!(v.tracks_2d.iter().all(|x| x.is_finite()));
    assert!(v.tracks_3d.iter().all(|x| x.is_finite()));
    for i in 0..n {
        let q = v.query_frame[i] as usize;
        assert!(!v.occluded[[i, q]], "track {i} hidden at its query frame");
        for j in 0..t {
            assert!(!v.out_of_frame[[i, j]] || v.occluded[[i, j]]);
            let (x, y) = (v.tracks_2d[[i, j, 0]], v.tracks_2d[[i, j, 1]]);
            let inside = x >= 0.0 && y >= 0.0 && x < 64.0 && y < 48.0;
            assert!(inside || v.out_of_frame[[i, j]]);
        }
        assert_eq!(v.dynamic[i], v.track_object[i] > 0);
    }
    // the world point projects to the 2D track with the stored cameras
    for i in 0..n {
        for j in 0..t {
            if v.out_of_frame[[i, j]] {
                continue;
            }
            let e = &v.extrinsics_w2c[j];
            let k = v.intrinsics[j];
            let p = [
                v.tracks_3d[[i, j, 0]],
                v.tracks_3d[[i, j, 1]],
                v.tracks_3d[[i, j, 2]],
            ];
            let c: Vec<f32> = (0..3)
                .map(|r| e[r][0] * p[0] + e[r][1] * p[1] + e[r][2] * p[2] + e[r][3])
                .collect();
            let (x, y) = (k[0] * c[0] / c[2] + k[2], k[1] * c[1] / c[2] + k[3]);
            assert!((x - v.tracks_2d[[i, j, 0]]).abs() < 0.05);
            assert!((y - v.tracks_2d[[i, j, 1]]).abs() < 0.05);
        }
    }
    let agree = (0..n)
        .flat_map(|i| (0..t).map(move |j| (i, j)))
        .filter(|&(i, j)| !v.occluded[[i, j]])
        .filter(|&(i, j)| {
            let (x, y) = (v.tracks_2d[[i, j, 0]], v.tracks_2d[[i, j, 1]]);
            v.object_id[[j, y as usize, x as usize]] as i32 == v.track_object[i]
        })
        .count();
    let vis = v.occluded.iter().filter(|&&o| !o).count();
    assert!(agree as f64 >= 0.8 * vis as f64, "{agree} of {vis}");
}

#[test]
fn synth_tracks_mix_dynamic_and_start_anywhere() {
    let cfg = SynthConfig {
        frames: 8,
        tracks: 200,
        ..tiny_cfg()
    };
    let v = render_video(&cfg, 1).unwrap();
    let dyn_share = v.dynamic.iter().filter(|&&d| d).count() as f64 / 200.0;
    assert!((0.3..0.7).contains(&dyn_share), "dynamic share {dyn_share}");
    let starts: std::collections::BTreeSet<i32> = v.query_frame.iter().copied().collect();
    assert!(starts.len() >= 5, "query frames {starts:?}");
    // objects move: dynamic tracks' world positions change over time
    let i = v.dynamic.iter().position(|&d| d).unwrap();
    let p0 = v.tracks_3d.slice(ndarray::s![i, 0, ..]).to_owned();
    let p1 = v.tracks_3d.slice(ndarray::s![i, 7, ..]).to_owned();
    assert!((&p0 - &p1).iter().map(|x| x * x).sum::<f32>() > 1e-6);
    // static ones do not
    let i = v.dynamic.iter().position(|&d| !d).unwrap();
    let p0 = v.tracks_3d.slice(ndarray::s![i, 0, ..]).to_owned();
    let p1 = v.tracks_3d.slice(ndarray::s![i, 7, ..]).to_owned();
    assert_eq!(p0, p1);
}

#[test]
fn synth_deterministic_regardless_of_threads() {
    let cfg = tiny_cfg();
    let a = render_video(&cfg, 1).unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let b = pool.install(|| render_video(&cfg, 1).unwrap());
    assert_eq!(a.frames, b.frames);
    assert_eq!(a.tracks_2d, b.tracks_2d);
    assert_eq!(a.occluded, b.occluded);
    assert_eq!(a.object_poses, b.object_poses);
    let c = render_video(
        &SynthConfig {
            seed: 43,
            ..cfg.clone()
        },
        1,
    )
    .unwrap();
    assert_ne!(a.frames, c.frames);
    // same seed, files: identical bytes
    let d1 = tempfile::tempdir().unwrap();
    let d2 = tempfile::tempdir().unwrap();
    let cfg1 = SynthConfig { videos: 1, ..cfg };
    generate(&cfg1, &d1.path().join("x"), &|_| {}).unwrap();
    pool.install(|| generate(&cfg1, &d2.path().join("x"), &|_| {}))
        .unwrap();
    for rel in [
        "dataset.json",
        "synth_0000/annotations.npz",
        "synth_0000/frames/00003.png",
    ] {
        let a = std::fs::read(d1.path().join("x").join(rel)).unwrap();
        let b = std::fs::read(d2.path().join("x").join(rel)).unwrap();
        assert!(a == b, "{rel} differs");
    }
}

#[test]
fn synth_config_errors() {
    let ok = tiny_cfg();
    assert!(ok.validate().is_ok());
    let cases = [
        (
            SynthConfig {
                frames: 0,
                ..ok.clone()
            },
            "frames",
        ),
        (
            SynthConfig {
                frames: 1,
                ..ok.clone()
            },
            "frames",
        ),
        (
            SynthConfig {
                videos: 0,
                ..ok.clone()
            },
            "videos",
        ),
        (
            SynthConfig {
                width: 4,
                ..ok.clone()
            },
            "width",
        ),
        (
            SynthConfig {
                tracks: 0,
                ..ok.clone()
            },
            "tracks",
        ),
        (
            SynthConfig {
                objects: (5, 2),
                ..ok.clone()
            },
            "objects",
        ),
        (
            SynthConfig {
                static_camera_share: 1.5,
                ..ok.clone()
            },
            "static_camera_share",
        ),
        (
            SynthConfig {
                supersample: 0,
                ..ok.clone()
            },
            "supersample",
        ),
        (
            SynthConfig {
                textures: Some("/nonexistent/textures".into()),
                ..ok.clone()
            },
            "textures",
        ),
    ];
    let cases = cases.into_iter().chain([
        (
            SynthConfig {
                frames: 100_000,
                width: 512,
                height: 512,
                ..ok.clone()
            },
            "frames/width/height",
        ),
        (
            SynthConfig {
                tracks: 10_000_000,
                ..ok.clone()
            },
            "tracks",
        ),
    ]);
    for (cfg, field) in cases {
        let e = render_video(&cfg, 0).unwrap_err().to_string();
        assert!(e.contains(field), "{e}");
    }
    let empty = tempfile::tempdir().unwrap();
    std::fs::write(empty.path().join("notes.txt"), "x").unwrap();
    let cfg = SynthConfig {
        textures: Some(empty.path().into()),
        ..ok.clone()
    };
    let e = render_video(&cfg, 0).unwrap_err().to_string();
    assert!(e.contains("no JPEG or PNG"), "{e}");
    assert!(SynthConfig::preset("nope")
        .unwrap_err()
        .to_string()
        .contains("nope"));
    let v = SynthConfig::preset("val").unwrap();
    assert_eq!((v.videos, v.frames, v.width, v.height), (30, 48, 512, 384));
    assert_eq!(v.effective_preset().as_deref(), Some("val"));
    let sub = SynthConfig {
        videos: 4,
        ..v.clone()
    };
    assert_eq!(sub.effective_preset().as_deref(), Some("val"));
    let changed = SynthConfig { frames: 24, ..v };
    assert_eq!(changed.effective_preset(), None);
    assert!(SynthConfig::preset("train").unwrap().validate().is_ok());
}

#[test]
fn synth_generate_refuses_non_empty_folder() {
    let d = tempfile::tempdir().unwrap();
    let f = d.path().join("precious.txt");
    std::fs::write(&f, "user data").unwrap();
    let e = generate(&tiny_cfg(), d.path(), &|_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("not empty"), "{e}");
    assert_eq!(std::fs::read_to_string(&f).unwrap(), "user data");
    assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
    let e = generate(&tiny_cfg(), &f, &|_| {}).unwrap_err().to_string();
    assert!(e.contains("not a folder"), "{e}");
}

#[test]
fn synth_photo_textures() {
    let d = tempfile::tempdir().unwrap();
    let mut img = image::RgbImage::new(40, 30);
    for (x, y, p) in img.enumerate_pixels_mut() {
        *p = image::Rgb([(x * 6) as u8, (y * 8) as u8, ((x ^ y) * 4) as u8]);
    }
    img.save(d.path().join("a.png")).unwrap();
    let cfg = SynthConfig {
        textures: Some(d.path().into()),
        photo_share: 1.0,
        ..tiny_cfg()
    };
    let v = render_video(&cfg, 0).unwrap();
    assert_eq!(v.frames.len(), 6);
    // a broken image is a clear error naming the file
    std::fs::write(d.path().join("b.jpg"), b"not a jpeg").unwrap();
    let mut found = false;
    for i in 0..8 {
        if let Err(e) = render_video(&cfg, i) {
            assert!(e.to_string().contains("b.jpg"), "{e}");
            found = true;
            break;
        }
    }
    assert!(found);
}

/// The dense-correspondence recipe of docs/formats.md, run on the float16 depth as stored:
/// correspondences that pass its z-buffer test land on the same object, and many pass.
#[test]
fn synth_dense_correspondences_follow_the_objects() {
    let cfg = SynthConfig {
        width: 96,
        height: 72,
        frames: 5,
        ..tiny_cfg()
    };
    let v = render_video(&cfg, 0).unwrap();
    let (h, w) = (72usize, 96usize);
    let inv4 = |m: &[[f32; 4]; 4]| {
        let a = super::math::Affine {
            m: M3([
                [m[0][0] as f64, m[0][1] as f64, m[0][2] as f64],
                [m[1][0] as f64, m[1][1] as f64, m[1][2] as f64],
                [m[2][0] as f64, m[2][1] as f64, m[2][2] as f64],
            ]),
            t: v3(m[0][3] as f64, m[1][3] as f64, m[2][3] as f64),
        };
        (a, a.inverse())
    };
    let pose = |t: usize, k: usize| {
        let mut m = [[0f32; 4]; 4];
        for (r, row) in m.iter_mut().enumerate() {
            for (c, x) in row.iter_mut().enumerate() {
                *x = v.object_poses[[t, k, r, c]];
            }
        }
        inv4(&m)
    };
    let (i, j) = (0usize, 3usize);
    let (_, c2w_i) = inv4(&v.extrinsics_w2c[i]);
    let (w2c_j, _) = inv4(&v.extrinsics_w2c[j]);
    let ki = v.intrinsics[i].map(|x| x as f64);
    let kj = v.intrinsics[j].map(|x| x as f64);
    let (mut visible, mut agree, mut total) = (0, 0, 0);
    let (mut dyn_visible, mut dyn_total) = (0, 0);
    for y in 0..h {
        for x in 0..w {
            let z = half::f16::from_f32(v.depth[[i, y, x]]).to_f32() as f64;
            let k = v.object_id[[i, y, x]] as usize;
            if !z.is_finite() || k == 255 {
                continue;
            }
            total += 1;
            dyn_total += usize::from(k > 0);
            let xc = v3(
                (x as f64 + 0.5 - ki[2]) / ki[0] * z,
                (y as f64 + 0.5 - ki[3]) / ki[1] * z,
                z,
            );
            let xo = pose(i, k).1.apply(c2w_i.apply(xc));
            let xj = w2c_j.apply(pose(j, k).0.apply(xo));
            if xj.z <= 0.0 {
                continue;
            }
            let (u, q) = (kj[0] * xj.x / xj.z + kj[2], kj[1] * xj.y / xj.z + kj[3]);
            if !(0.0..w as f64).contains(&u) || !(0.0..h as f64).contains(&q) {
                continue;
            }
            let (qx, qy) = (u.floor() as usize, q.floor() as usize);
            let dj = half::f16::from_f32(v.depth[[j, qy, qx]]).to_f32() as f64;
            if (dj - xj.z).abs() <= CORRESPONDENCE_RELATIVE * xj.z + CORRESPONDENCE_ABSOLUTE {
                visible += 1;
                dyn_visible += usize::from(k > 0);
                if v.object_id[[j, qy, qx]] as usize == k {
                    agree += 1;
                }
            }
        }
    }
    eprintln!(
        "dense: {visible} of {total} visible, {agree} on the same object; moving objects: \
         {dyn_visible} of {dyn_total} visible"
    );
    assert!(dyn_total > 100 && dyn_visible as f64 > 0.3 * dyn_total as f64);
    assert!(visible as f64 > 0.3 * total as f64, "{visible} of {total}");
    assert!(agree as f64 > 0.97 * visible as f64, "{agree} of {visible}");
}
