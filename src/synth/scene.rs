//! The scene model: analytic primitives (spheres/ellipsoids, boxes, quads, planes) with UV
//! parameterisations, a static room with background layers, independently moving objects
//! (smooth rigid motion, rotation, uniform scale change) and a smoothly moving pinhole camera.
//!
//! World axes follow OpenCV's camera at rest: x right, y down, z forward; the floor is the
//! plane y = 0 and everything above it has y < 0. Time is `tau = t / FPS` seconds, so motion per
//! frame does not depend on the clip length.

use std::f64::consts::{PI, TAU};
use std::path::PathBuf;

use super::math::{v3, Affine, Sim, M3, V3};
use super::rng::Rng;
use super::texture::{self, Texture};
use super::SynthConfig;
use crate::error::Result;

/// Frames per second of the synthetic clips (defines per-frame motion).
pub const FPS: f64 = 24.0;

/// The canonical shapes. Canonical spaces: `Sphere` the unit sphere, `Box` the cube
/// [-1, 1]^3, `Quad` the square [-1, 1]^2 in the plane z = 0 (two-sided), `Plane` the whole
/// plane z = 0 (two-sided).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shape {
    Sphere,
    Box,
    Quad,
    Plane,
}

/// One textured primitive, owned by the static scene (`owner == 0`) or by moving object
/// `owner` (1..=K).
#[derive(Clone, Debug)]
pub struct Primitive {
    pub shape: Shape,
    pub owner: usize,
    /// Canonical space -> owner's object space (rotation times axis scales, translation).
    /// Its columns are orthogonal.
    pub local: Affine,
    /// Half extents along the canonical axes, in object metres (for UVs).
    pub ext: V3,
    /// Index into [`Scene::textures`].
    pub texture: usize,
    /// Texels per object metre.
    pub tpm: f64,
    /// UV offset in texels.
    pub uv_offset: (f64, f64),
    /// Sphere only: how many mirrored texture pairs wrap around the equator.
    pub wraps: f64,
}

/// Smooth object motion: object-to-world similarity as a function of time.
#[derive(Clone, Debug)]
pub struct ObjectMotion {
    pub c0: V3,
    pub vel: V3,
    pub amp: V3,
    pub omega: V3,
    pub phase: V3,
    pub r0: M3,
    pub spin_axis: V3,
    pub spin_rate: f64,
    pub wobble_axis: V3,
    pub wobble_amp: f64,
    pub wobble_freq: f64,
    pub wobble_phase: f64,
    pub scale_amp: f64,
    pub scale_freq: f64,
    pub scale_phase: f64,
}

impl ObjectMotion {
    /// A motionless object at `c` (tests).
    pub fn fixed(c: V3) -> ObjectMotion {
        ObjectMotion {
            c0: c,
            vel: V3::default(),
            amp: V3::default(),
            omega: V3::default(),
            phase: V3::default(),
            r0: M3::IDENTITY,
            spin_axis: v3(0.0, 1.0, 0.0),
            spin_rate: 0.0,
            wobble_axis: v3(1.0, 0.0, 0.0),
            wobble_amp: 0.0,
            wobble_freq: 0.0,
            wobble_phase: 0.0,
            scale_amp: 0.0,
            scale_freq: 0.0,
            scale_phase: 0.0,
        }
    }

    /// Object-to-world at time `tau` seconds.
    pub fn pose(&self, tau: f64) -> Sim {
        let osc = |i: usize| {
            self.amp.get(i)
                * ((self.omega.get(i) * tau + self.phase.get(i)).sin() - self.phase.get(i).sin())
        };
        let t = self.c0 + self.vel * tau + v3(osc(0), osc(1), osc(2));
        let r = M3::rotation(
            self.wobble_axis,
            self.wobble_amp
                * ((self.wobble_freq * tau + self.wobble_phase).sin() - self.wobble_phase.sin()),
        )
        .mul(&M3::rotation(self.spin_axis, self.spin_rate * tau))
        .mul(&self.r0);
        let s = (self.scale_amp
            * ((self.scale_freq * tau + self.scale_phase).sin() - self.scale_phase.sin()))
        .exp();
        Sim { r, t, s }
    }
}

/// Smooth camera motion (position and yaw/pitch/roll as offsets plus sinusoids).
#[derive(Clone, Debug)]
pub struct CameraPath {
    pub c0: V3,
    pub vel: V3,
    pub amp: V3,
    pub omega: V3,
    pub phase: V3,
    /// yaw, pitch, roll at rest.
    pub angles0: V3,
    pub angle_rate: V3,
    pub angle_amp: V3,
    pub angle_omega: V3,
    pub angle_phase: V3,
}

impl CameraPath {
    /// A camera at `c` with the given yaw/pitch/roll, not moving.
    pub fn fixed(c: V3, angles: V3) -> CameraPath {
        CameraPath {
            c0: c,
            vel: V3::default(),
            amp: V3::default(),
            omega: V3::default(),
            phase: V3::default(),
            angles0: angles,
            angle_rate: V3::default(),
            angle_amp: V3::default(),
            angle_omega: V3::default(),
            angle_phase: V3::default(),
        }
    }

    /// Camera-to-world rotation and camera centre at time `tau`.
    pub fn c2w(&self, tau: f64) -> (M3, V3) {
        let osc = |a: V3, w: V3, p: V3, i: usize| {
            a.get(i) * ((w.get(i) * tau + p.get(i)).sin() - p.get(i).sin())
        };
        let c = self.c0
            + self.vel * tau
            + v3(
                osc(self.amp, self.omega, self.phase, 0),
                osc(self.amp, self.omega, self.phase, 1),
                osc(self.amp, self.omega, self.phase, 2),
            );
        let ang = |i: usize| {
            self.angles0.get(i)
                + self.angle_rate.get(i) * tau
                + osc(self.angle_amp, self.angle_omega, self.angle_phase, i)
        };
        (M3::euler(ang(0), ang(1), ang(2)), c)
    }

    /// World-to-camera at time `tau`.
    pub fn w2c(&self, tau: f64) -> Affine {
        let (r, c) = self.c2w(tau);
        let rt = r.transpose();
        Affine {
            m: rt,
            t: -rt.mul_v(c),
        }
    }
}

/// Appearance over time: brightness drift, tint, sensor noise, light.
#[derive(Clone, Debug)]
pub struct Appearance {
    /// Direction towards the light (world), at tau = 0.
    pub light: V3,
    /// Light direction turns about the vertical at this rate (rad/s).
    pub light_rate: f64,
    pub ambient: f32,
    pub diffuse: f32,
    pub gain: f32,
    pub tint: [f32; 3],
    pub drift_amp: f32,
    pub drift_freq: f64,
    pub drift_phase: f64,
    /// Gaussian sensor noise, standard deviation in [0, 1] intensity units.
    pub noise: f32,
}

/// A complete synthetic scene: everything needed to render any frame.
#[derive(Clone, Debug)]
pub struct Scene {
    pub width: usize,
    pub height: usize,
    pub frames: usize,
    /// fx, fy, cx, cy (pixels, raster convention).
    pub k: [f64; 4],
    pub prims: Vec<Primitive>,
    /// Moving objects 1..=K (index 0 of this list is object 1).
    pub objects: Vec<ObjectMotion>,
    pub camera: CameraPath,
    pub textures: Vec<Texture>,
    pub look: Appearance,
}

impl Scene {
    /// Number of moving objects K.
    pub fn num_objects(&self) -> usize {
        self.objects.len()
    }
}

/// A quad primitive through `centre` spanned by unit vectors `u`, `v` with half sizes `eu`,
/// `ev`.
pub fn quad(centre: V3, u: V3, v: V3, eu: f64, ev: f64) -> (Affine, V3) {
    let n = u.cross(v).normalized();
    (
        Affine {
            m: M3::from_cols(u * eu, v * ev, n),
            t: centre,
        },
        v3(eu, ev, 1.0),
    )
}

/// A box or ellipsoid with half extents `e`, rotated by `r`, centred at `c`.
pub fn solid(c: V3, r: M3, e: V3) -> (Affine, V3) {
    (
        Affine {
            m: r.mul(&M3::diag(e)),
            t: c,
        },
        e,
    )
}

/// Textures of the scene: procedural, or crops of photographs from the textures folder.
struct TexturePool<'a> {
    photos: &'a [PathBuf],
    photo_share: f64,
    textures: Vec<Texture>,
}

impl TexturePool<'_> {
    fn add(&mut self, rng: &mut Rng) -> Result<usize> {
        let t = if !self.photos.is_empty() && rng.chance(self.photo_share) {
            let p = &self.photos[rng.below(self.photos.len())];
            texture::photo(rng, p)?
        } else {
            texture::procedural(rng)
        };
        self.textures.push(t);
        Ok(self.textures.len() - 1)
    }
}

/// Samples scene `index` of the dataset described by `cfg` (`photos`: the textures folder's
/// images, possibly empty).
pub fn build(cfg: &SynthConfig, index: usize, photos: &[PathBuf]) -> Result<Scene> {
    let mut rng = Rng::derive(cfg.seed, &[0x5CE9E, index as u64]);
    let (w, h) = (cfg.width as f64, cfg.height as f64);
    let hfov = rng.range(45.0, 75.0_f64).to_radians();
    let f = w / 2.0 / (hfov / 2.0).tan();
    let k = [f, f, w / 2.0, h / 2.0];
    let mut pool = TexturePool {
        photos,
        photo_share: cfg.photo_share,
        textures: Vec::new(),
    };
    let mut prims = Vec::new();

    // --- the room: floor, ceiling, four walls (two-sided quads), each its own texture.
    let wx = rng.range(6.0, 18.0);
    let zb = rng.range(12.0, 35.0);
    let zf = rng.range(4.0, 10.0);
    let hc = rng.range(4.0, 12.0);
    let zc = (zb - zf) / 2.0;
    let zh = (zb + zf) / 2.0;
    let (ex, ey, ez) = (v3(1.0, 0.0, 0.0), v3(0.0, 1.0, 0.0), v3(0.0, 0.0, 1.0));
    let walls = [
        quad(v3(0.0, 0.0, zc), ex, ez, wx, zh),              // floor
        quad(v3(0.0, -hc, zc), ex, ez, wx, zh),              // ceiling
        quad(v3(0.0, -hc / 2.0, zb), ex, ey, wx, hc / 2.0),  // back
        quad(v3(0.0, -hc / 2.0, -zf), ex, ey, wx, hc / 2.0), // front (behind the camera)
        quad(v3(-wx, -hc / 2.0, zc), ez, ey, zh, hc / 2.0),  // left
        quad(v3(wx, -hc / 2.0, zc), ez, ey, zh, hc / 2.0),   // right
    ];
    for (local, ext) in walls {
        let tex = pool.add(&mut rng)?;
        prims.push(Primitive {
            shape: Shape::Quad,
            owner: 0,
            local,
            ext,
            texture: tex,
            tpm: rng.range(25.0, 90.0),
            uv_offset: (rng.range(0.0, 512.0), rng.range(0.0, 512.0)),
            wraps: 1.0,
        });
    }

    // --- background layers (billboards) and static solids.
    for _ in 0..rng.int(1, 4) {
        let (eu, ev) = (rng.range(0.6, 3.5), rng.range(0.5, 2.5));
        let yaw = rng.range(-0.9, 0.9);
        let u = v3(yaw.cos(), 0.0, -yaw.sin());
        let z = rng.range(5.0, (zb - 1.0).max(6.0));
        let x = rng.range(-0.7, 0.7) * wx;
        let y = if rng.chance(0.6) {
            -ev
        } else {
            -rng.range(ev, (hc * 0.8).max(ev + 0.1))
        };
        let (local, ext) = quad(v3(x, y, z), u, ey, eu, ev);
        let tex = pool.add(&mut rng)?;
        prims.push(Primitive {
            shape: Shape::Quad,
            owner: 0,
            local,
            ext,
            texture: tex,
            tpm: rng.range(40.0, 140.0),
            uv_offset: (rng.range(0.0, 512.0), rng.range(0.0, 512.0)),
            wraps: 1.0,
        });
    }
    for _ in 0..rng.int(0, 3) {
        let sphere = rng.chance(0.25);
        let e = if sphere {
            let r = rng.range(0.3, 1.2);
            v3(r, r, r)
        } else {
            v3(
                rng.range(0.3, 1.5),
                rng.range(0.3, 1.5),
                rng.range(0.3, 1.5),
            )
        };
        let c = v3(
            rng.range(-0.7, 0.7) * wx,
            -e.y,
            rng.range(6.0, (zb - 2.0).max(7.0)),
        );
        let r = M3::rotation(ey, rng.range(0.0, TAU));
        let (local, ext) = solid(c, r, e);
        let tex = pool.add(&mut rng)?;
        prims.push(Primitive {
            shape: if sphere { Shape::Sphere } else { Shape::Box },
            owner: 0,
            local,
            ext,
            texture: tex,
            tpm: rng.range(60.0, 200.0),
            uv_offset: (rng.range(0.0, 512.0), rng.range(0.0, 512.0)),
            wraps: rng.int(1, 3) as f64,
        });
    }

    // --- the camera.
    let cam_h = rng.range(1.0, 2.2);
    let c0 = v3(rng.range(-0.3, 0.3) * wx, -cam_h, rng.range(-0.5, 1.0));
    let angles0 = v3(
        rng.range(-0.4, 0.4),
        -rng.range(0.03, 0.3),
        rng.range(-0.05, 0.05),
    );
    let camera = if rng.chance(cfg.static_camera_share) {
        CameraPath::fixed(c0, angles0)
    } else {
        let dir = v3(rng.normal(), 0.3 * rng.normal(), rng.normal()).normalized();
        let mut omega = V3::default();
        let mut amp = V3::default();
        let mut aomega = V3::default();
        let mut aamp = V3::default();
        let mut phase = V3::default();
        let mut aphase = V3::default();
        let amax = [0.12, 0.08, 0.04];
        for (i, &am) in amax.iter().enumerate() {
            let w = rng.range(0.6, 3.0);
            let a = rng.range(0.0, 0.5).min(0.9 / w);
            let aw = rng.range(0.5, 3.0);
            let aa = rng.range(0.0, am);
            set(&mut omega, i, w);
            set(&mut amp, i, a);
            set(&mut aomega, i, aw);
            set(&mut aamp, i, aa);
            set(&mut phase, i, rng.range(0.0, TAU));
            set(&mut aphase, i, rng.range(0.0, TAU));
        }
        CameraPath {
            c0,
            vel: dir * rng.range(0.0, 0.8),
            amp,
            omega,
            phase,
            angles0,
            angle_rate: v3(
                rng.range(-0.2, 0.2),
                rng.range(-0.06, 0.06),
                rng.range(-0.03, 0.03),
            ),
            angle_amp: aamp,
            angle_omega: aomega,
            angle_phase: aphase,
        }
    };

    // --- moving objects.
    let (kmin, kmax) = cfg.objects;
    let n_obj = rng.int(kmin, kmax);
    let (r_c2w, c_cam) = camera.c2w(0.0);
    let mut objects = Vec::with_capacity(n_obj);
    for id in 1..=n_obj {
        let pick = rng.f64();
        let (shape, e) = if pick < 0.3 {
            let r = rng.range(0.2, 0.7);
            let e = if rng.chance(0.4) {
                v3(r, r, r)
            } else {
                v3(r, r * rng.range(0.5, 1.5), r * rng.range(0.5, 1.5))
            };
            (Shape::Sphere, e)
        } else if pick < 0.7 {
            (
                Shape::Box,
                v3(
                    rng.range(0.15, 0.7),
                    rng.range(0.15, 0.7),
                    rng.range(0.15, 0.7),
                ),
            )
        } else {
            (
                Shape::Quad,
                v3(rng.range(0.25, 0.9), rng.range(0.25, 0.9), 1.0),
            )
        };
        let (local, ext) = if shape == Shape::Quad {
            quad(V3::default(), ex, ey, e.x, e.y)
        } else {
            solid(V3::default(), M3::IDENTITY, e)
        };
        let tex = pool.add(&mut rng)?;
        prims.push(Primitive {
            shape,
            owner: id,
            local,
            ext,
            texture: tex,
            tpm: rng.range(80.0, 260.0),
            uv_offset: (rng.range(0.0, 512.0), rng.range(0.0, 512.0)),
            wraps: rng.int(1, 3) as f64,
        });
        let mut radius =
            e.x.max(e.y)
                .max(if shape == Shape::Quad { 0.0 } else { e.z })
                * 1.8;
        // Compound objects: a third of them get one or two rigidly attached parts.
        if rng.chance(0.35) {
            let main =
                e.x.max(e.y)
                    .max(if shape == Shape::Quad { 0.3 } else { e.z });
            for _ in 0..rng.int(1, 2) {
                let pe = v3(
                    main * rng.range(0.3, 0.7),
                    main * rng.range(0.3, 0.7),
                    main * rng.range(0.3, 0.7),
                );
                let sphere = rng.chance(0.5);
                let pe = if sphere { v3(pe.x, pe.x, pe.x) } else { pe };
                let off = rng.unit() * (main * rng.range(0.6, 1.0));
                let (local, ext) = solid(off, M3::rotation(rng.unit(), rng.range(0.0, PI)), pe);
                let texture = if rng.chance(0.5) {
                    tex
                } else {
                    pool.add(&mut rng)?
                };
                prims.push(Primitive {
                    shape: if sphere { Shape::Sphere } else { Shape::Box },
                    owner: id,
                    local,
                    ext,
                    texture,
                    tpm: rng.range(80.0, 260.0),
                    uv_offset: (rng.range(0.0, 512.0), rng.range(0.0, 512.0)),
                    wraps: rng.int(1, 3) as f64,
                });
                radius = radius.max(off.norm() + pe.x.max(pe.y).max(pe.z) * 1.8);
            }
        }
        // Motion, re-drawn (up to 20 times) while the object would come within 0.4 m of the
        // camera's centre in some frame.
        let mut motion = sample_motion(&mut rng, &k, (w, h), r_c2w, c_cam);
        for _ in 0..20 {
            let too_close = (0..cfg.frames).any(|t| {
                let tau = t as f64 / FPS;
                let p = motion.pose(tau);
                (p.t - camera.c2w(tau).1).norm() < radius * p.s + 0.4
            });
            if !too_close {
                break;
            }
            motion = sample_motion(&mut rng, &k, (w, h), r_c2w, c_cam);
        }
        objects.push(motion);
    }

    // --- appearance.
    let look = Appearance {
        light: v3(
            rng.range(-1.0, 1.0),
            -rng.range(0.5, 1.5),
            rng.range(-1.0, 1.0),
        )
        .normalized(),
        light_rate: rng.range(-0.15, 0.15),
        ambient: rng.range(0.35, 0.6) as f32,
        diffuse: rng.range(0.4, 0.75) as f32,
        gain: rng.range(0.85, 1.15) as f32,
        tint: [
            rng.range(0.92, 1.08) as f32,
            rng.range(0.92, 1.08) as f32,
            rng.range(0.92, 1.08) as f32,
        ],
        drift_amp: rng.range(0.0, 0.15) as f32,
        drift_freq: rng.range(0.3, 2.0),
        drift_phase: rng.range(0.0, TAU),
        noise: (rng.range(1.0, 4.0) / 255.0) as f32,
    };
    Ok(Scene {
        width: cfg.width,
        height: cfg.height,
        frames: cfg.frames,
        k,
        prims,
        objects,
        camera,
        textures: pool.textures,
        look,
    })
}

/// A random object motion starting somewhere in (or just outside) the first frame's view.
fn sample_motion(
    rng: &mut Rng,
    k: &[f64; 4],
    (w, h): (f64, f64),
    r_c2w: M3,
    c_cam: V3,
) -> ObjectMotion {
    let d = rng.range(2.0, 9.0);
    let (u, v) = (rng.range(-0.15, 1.15) * w, rng.range(-0.1, 1.0) * h);
    let xc = v3((u - k[2]) / k[0] * d, (v - k[3]) / k[1] * d, d);
    let mut c = r_c2w.mul_v(xc) + c_cam;
    if c.y > -0.3 {
        c.y = -rng.range(0.3, 1.5);
    }
    let mut omega = V3::default();
    let mut amp = V3::default();
    let mut phase = V3::default();
    for i in 0..3 {
        let w = rng.range(1.0, 4.0);
        let a = rng.range(0.0, if i == 1 { 0.5 } else { 1.5 }).min(1.5 / w);
        set(&mut omega, i, w);
        set(&mut amp, i, a);
        set(&mut phase, i, rng.range(0.0, TAU));
    }
    let dir = v3(rng.normal(), 0.3 * rng.normal(), rng.normal()).normalized();
    let scaling = rng.chance(0.6);
    ObjectMotion {
        c0: c,
        vel: dir * rng.range(0.0, 1.0),
        amp,
        omega,
        phase,
        r0: M3::rotation(rng.unit(), rng.range(0.0, PI)),
        spin_axis: rng.unit(),
        spin_rate: rng.range(-2.5, 2.5),
        wobble_axis: rng.unit(),
        wobble_amp: rng.range(0.0, 0.5),
        wobble_freq: rng.range(0.5, 3.0),
        wobble_phase: rng.range(0.0, TAU),
        scale_amp: if scaling { rng.range(0.05, 0.35) } else { 0.0 },
        scale_freq: rng.range(0.5, 3.0),
        scale_phase: rng.range(0.0, TAU),
    }
}

fn set(v: &mut V3, i: usize, x: f64) {
    match i {
        0 => v.x = x,
        1 => v.y = x,
        _ => v.z = x,
    }
}
