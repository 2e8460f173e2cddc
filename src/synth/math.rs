//! Small 3D math for the generator: vectors, 3x3 matrices, affine and similarity transforms.
//! Everything is `f64` so the exact occlusion test has error far below its tolerance.

use std::ops::{Add, Mul, Neg, Sub};

/// A 3-vector.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct V3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// Shorthand constructor.
pub const fn v3(x: f64, y: f64, z: f64) -> V3 {
    V3 { x, y, z }
}

impl V3 {
    pub fn dot(self, o: V3) -> f64 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }
    pub fn cross(self, o: V3) -> V3 {
        v3(
            self.y * o.z - self.z * o.y,
            self.z * o.x - self.x * o.z,
            self.x * o.y - self.y * o.x,
        )
    }
    pub fn norm(self) -> f64 {
        self.dot(self).sqrt()
    }
    pub fn normalized(self) -> V3 {
        let n = self.norm();
        if n > 0.0 {
            self * (1.0 / n)
        } else {
            v3(0.0, 0.0, 1.0)
        }
    }
    pub fn mul_elem(self, o: V3) -> V3 {
        v3(self.x * o.x, self.y * o.y, self.z * o.z)
    }
    pub fn get(self, i: usize) -> f64 {
        match i {
            0 => self.x,
            1 => self.y,
            _ => self.z,
        }
    }
}

impl Add for V3 {
    type Output = V3;
    fn add(self, o: V3) -> V3 {
        v3(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}
impl Sub for V3 {
    type Output = V3;
    fn sub(self, o: V3) -> V3 {
        v3(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}
impl Mul<f64> for V3 {
    type Output = V3;
    fn mul(self, s: f64) -> V3 {
        v3(self.x * s, self.y * s, self.z * s)
    }
}
impl Neg for V3 {
    type Output = V3;
    fn neg(self) -> V3 {
        v3(-self.x, -self.y, -self.z)
    }
}

/// A row-major 3x3 matrix.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct M3(pub [[f64; 3]; 3]);

impl M3 {
    pub const IDENTITY: M3 = M3([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);

    pub fn from_cols(a: V3, b: V3, c: V3) -> M3 {
        M3([[a.x, b.x, c.x], [a.y, b.y, c.y], [a.z, b.z, c.z]])
    }
    pub fn diag(d: V3) -> M3 {
        M3([[d.x, 0.0, 0.0], [0.0, d.y, 0.0], [0.0, 0.0, d.z]])
    }
    pub fn col(&self, j: usize) -> V3 {
        v3(self.0[0][j], self.0[1][j], self.0[2][j])
    }
    pub fn mul_v(&self, v: V3) -> V3 {
        let m = &self.0;
        v3(
            m[0][0] * v.x + m[0][1] * v.y + m[0][2] * v.z,
            m[1][0] * v.x + m[1][1] * v.y + m[1][2] * v.z,
            m[2][0] * v.x + m[2][1] * v.y + m[2][2] * v.z,
        )
    }
    /// `self^T v`.
    pub fn tmul_v(&self, v: V3) -> V3 {
        let m = &self.0;
        v3(
            m[0][0] * v.x + m[1][0] * v.y + m[2][0] * v.z,
            m[0][1] * v.x + m[1][1] * v.y + m[2][1] * v.z,
            m[0][2] * v.x + m[1][2] * v.y + m[2][2] * v.z,
        )
    }
    pub fn mul(&self, o: &M3) -> M3 {
        let mut r = [[0.0; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, x) in row.iter_mut().enumerate() {
                *x = (0..3).map(|k| self.0[i][k] * o.0[k][j]).sum();
            }
        }
        M3(r)
    }
    pub fn transpose(&self) -> M3 {
        let m = &self.0;
        M3([
            [m[0][0], m[1][0], m[2][0]],
            [m[0][1], m[1][1], m[2][1]],
            [m[0][2], m[1][2], m[2][2]],
        ])
    }
    pub fn scale(&self, s: f64) -> M3 {
        let mut r = self.0;
        r.iter_mut().flatten().for_each(|x| *x *= s);
        M3(r)
    }
    pub fn det(&self) -> f64 {
        let m = &self.0;
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    }
    pub fn inverse(&self) -> M3 {
        let m = &self.0;
        let d = self.det();
        let c = |a: usize, b: usize, e: usize, f: usize| m[a][b] * m[e][f] - m[a][f] * m[e][b];
        let adj = [
            [c(1, 1, 2, 2), -c(0, 1, 2, 2), c(0, 1, 1, 2)],
            [-c(1, 0, 2, 2), c(0, 0, 2, 2), -c(0, 0, 1, 2)],
            [c(1, 0, 2, 1), -c(0, 0, 2, 1), c(0, 0, 1, 1)],
        ];
        M3(adj).scale(1.0 / d)
    }
    /// Rotation by `angle` radians about `axis` (Rodrigues).
    pub fn rotation(axis: V3, angle: f64) -> M3 {
        let a = axis.normalized();
        let (s, c) = angle.sin_cos();
        let t = 1.0 - c;
        M3([
            [
                t * a.x * a.x + c,
                t * a.x * a.y - s * a.z,
                t * a.x * a.z + s * a.y,
            ],
            [
                t * a.x * a.y + s * a.z,
                t * a.y * a.y + c,
                t * a.y * a.z - s * a.x,
            ],
            [
                t * a.x * a.z - s * a.y,
                t * a.y * a.z + s * a.x,
                t * a.z * a.z + c,
            ],
        ])
    }
    /// Rotation `Ry(yaw) * Rx(pitch) * Rz(roll)` (OpenCV axes: y down, so yaw turns about the
    /// vertical, pitch about the camera's x axis).
    pub fn euler(yaw: f64, pitch: f64, roll: f64) -> M3 {
        M3::rotation(v3(0.0, 1.0, 0.0), yaw)
            .mul(&M3::rotation(v3(1.0, 0.0, 0.0), pitch))
            .mul(&M3::rotation(v3(0.0, 0.0, 1.0), roll))
    }
}

/// An affine map `p -> m p + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Affine {
    pub m: M3,
    pub t: V3,
}

impl Affine {
    pub const IDENTITY: Affine = Affine {
        m: M3::IDENTITY,
        t: v3(0.0, 0.0, 0.0),
    };

    pub fn apply(&self, p: V3) -> V3 {
        self.m.mul_v(p) + self.t
    }
    /// `self ∘ o` (apply `o` first).
    pub fn compose(&self, o: &Affine) -> Affine {
        Affine {
            m: self.m.mul(&o.m),
            t: self.m.mul_v(o.t) + self.t,
        }
    }
    pub fn inverse(&self) -> Affine {
        let mi = self.m.inverse();
        Affine {
            m: mi,
            t: -mi.mul_v(self.t),
        }
    }
    /// Row-major 4x4 homogeneous matrix, as `f32`.
    pub fn to_4x4(&self) -> [[f32; 4]; 4] {
        let m = &self.m.0;
        let mut r = [[0.0f32; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                r[i][j] = m[i][j] as f32;
            }
            r[i][3] = self.t.get(i) as f32;
        }
        r[3][3] = 1.0;
        r
    }
}

/// A similarity transform `p -> s R p + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sim {
    pub r: M3,
    pub t: V3,
    pub s: f64,
}

impl Sim {
    pub const IDENTITY: Sim = Sim {
        r: M3::IDENTITY,
        t: v3(0.0, 0.0, 0.0),
        s: 1.0,
    };

    pub fn affine(&self) -> Affine {
        Affine {
            m: self.r.scale(self.s),
            t: self.t,
        }
    }
    pub fn apply(&self, p: V3) -> V3 {
        self.r.mul_v(p) * self.s + self.t
    }
    pub fn inverse_affine(&self) -> Affine {
        let rt = self.r.transpose().scale(1.0 / self.s);
        Affine {
            m: rt,
            t: -rt.mul_v(self.t),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synth_math_inverse_and_rotation() {
        let r = M3::rotation(v3(0.3, -1.0, 0.5), 0.7);
        let rt = r.transpose();
        let i = r.mul(&rt);
        for a in 0..3 {
            for b in 0..3 {
                let e = if a == b { 1.0 } else { 0.0 };
                assert!((i.0[a][b] - e).abs() < 1e-12);
            }
        }
        let a = Affine {
            m: r.scale(2.5),
            t: v3(1.0, 2.0, 3.0),
        };
        let p = v3(0.2, -0.4, 7.0);
        let q = a.inverse().apply(a.apply(p));
        assert!((q - p).norm() < 1e-12);
        let s = Sim {
            r,
            t: v3(1.0, 2.0, 3.0),
            s: 2.5,
        };
        assert!((s.inverse_affine().apply(s.apply(p)) - p).norm() < 1e-12);
    }
}
