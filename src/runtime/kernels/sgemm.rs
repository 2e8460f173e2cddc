//! f32 matrix products over slices: our own cache-blocked AVX-512 kernel and its scalar
//! reference (the op that swaps it in for tract's is [`crate::runtime::ops::matmul`]).
//!
//! At the full network's sizes (768 tokens, 1024-7168 channels) tract 0.23's f32 matmul
//! (`avx512_mmm_f32_16x12`, whole-K panels) runs at ~50 GFLOP/s on one core of the
//! Sapphire Rapids VM this project is measured on, a third of what MKL reaches there: a 16x12
//! tile holds only 12 of the 32 vector registers as accumulators and its panels span the whole
//! K axis, so every tile streams both operands from L2. [`sgemm`] is the classic BLIS layout
//! instead: the right operand packed into KC x NR panels ([`PackedB`]; constant weights once,
//! at load), the left packed per call into MC x KC blocks of MR-row micro-panels, and a
//! 14 x 32 micro-kernel (28 accumulators, two weight vectors and one broadcast per step) whose
//! weight panel stays in L1 across the block: 100-130 GFLOP/s on the same core
//! (`cargo bench --bench sgemm`).

/// Rows of the activation micro-panel (broadcast operand).
pub const MR: usize = 14;
/// Columns of the weight micro-panel (two 16-lane vectors).
pub const NR: usize = 32;
/// K-block: a KC x NR weight panel is 32 KiB (L1), a KC x MR activation panel 14 KiB.
pub const KC: usize = 256;
/// Activation rows per block (28 micro-panels): an MC x KC block is 392 KiB (L2).
pub const MC: usize = 392;

/// `B [k, n]` packed: per k-block of KC rows (the last may be shorter), per NR-column panel,
/// `kc x NR` values, row after row (columns past `n` are zero).
#[derive(Debug, Clone)]
pub struct PackedB {
    pub k: usize,
    pub n: usize,
    pub(crate) data: Vec<f32>,
}

impl PackedB {
    /// Packs the row-major `b [k, n]`.
    pub fn new(b: &[f32], k: usize, n: usize) -> PackedB {
        assert_eq!(
            b.len(),
            k * n,
            "PackedB::new: {} values for {k} x {n}",
            b.len()
        );
        let mut p = PackedB::empty(k, n);
        p.pack(
            b,
            Mat {
                off: 0,
                rs: n,
                cs: 1,
            },
        );
        p
    }

    /// An empty `k x n` packing, for [`PackedB::pack`] to fill.
    pub(crate) fn empty(k: usize, n: usize) -> PackedB {
        PackedB {
            k,
            n,
            data: Vec::new(),
        }
    }

    /// Repacks from `b` (element (kk, j) at `m.off + kk * m.rs + j * m.cs`), reusing the buffer.
    pub(crate) fn pack(&mut self, b: &[f32], m: Mat) {
        let (k, n) = (self.k, self.n);
        let np = n.div_ceil(NR);
        self.data.clear();
        self.data.resize(k * np * NR, 0.0);
        let data = &mut self.data;
        let mut off = 0;
        for k0 in (0..k).step_by(KC) {
            let kc = KC.min(k - k0);
            for p in 0..np {
                let (c0, c1) = (p * NR, ((p + 1) * NR).min(n));
                for kk in 0..kc {
                    let row = m.off + (k0 + kk) * m.rs;
                    let dst = &mut data[off + kk * NR..off + kk * NR + (c1 - c0)];
                    if m.cs == 1 {
                        dst.copy_from_slice(&b[row + c0..row + c1]);
                    } else {
                        for (j, d) in dst.iter_mut().enumerate() {
                            *d = b[row + (c0 + j) * m.cs];
                        }
                    }
                }
                off += kc * NR;
            }
        }
    }

    fn panels(&self) -> usize {
        self.n.div_ceil(NR)
    }

    /// Panel `p` of the k-block starting at row `k0`.
    fn panel(&self, k0: usize, p: usize) -> &[f32] {
        let kc = KC.min(self.k - k0);
        let off = k0 * self.panels() * NR + p * kc * NR;
        &self.data[off..off + kc * NR]
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        self.data.len() * 4
    }
}

/// Where a matrix lies in a flat buffer: element (i, j) at `off + i * rs + j * cs`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Mat {
    pub off: usize,
    pub rs: usize,
    pub cs: usize,
}

/// Packs rows `m0..m0 + mc`, columns `k0..k0 + kc` of `a` into MR-row micro-panels
/// (`kc x MR` each, column after column; rows past the block are zero).
fn pack_a(
    a: &[f32],
    am: Mat,
    (m0, mc): (usize, usize),
    (k0, kc): (usize, usize),
    out: &mut Vec<f32>,
) {
    let panels = mc.div_ceil(MR);
    out.clear();
    out.resize(panels * kc * MR, 0.0);
    for p in 0..panels {
        let base = p * kc * MR;
        let rows = MR.min(mc - p * MR);
        if am.cs == 1 && rows == MR {
            // Row slices once, then k outer: each step writes MR contiguous values.
            let start = |r: usize| am.off + (m0 + p * MR + r) * am.rs + k0;
            let src: [&[f32]; MR] = std::array::from_fn(|r| &a[start(r)..start(r) + kc]);
            for (kk, dst) in out[base..base + kc * MR].chunks_exact_mut(MR).enumerate() {
                for (d, s) in dst.iter_mut().zip(&src) {
                    *d = s[kk];
                }
            }
            continue;
        }
        for r in 0..rows {
            let row = am.off + (m0 + p * MR + r) * am.rs + k0 * am.cs;
            if am.cs == 1 {
                for (kk, &v) in a[row..row + kc].iter().enumerate() {
                    out[base + kk * MR + r] = v;
                }
            } else {
                for kk in 0..kc {
                    out[base + kk * MR + r] = a[row + kk * am.cs];
                }
            }
        }
    }
}

/// Which micro-kernel runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    Scalar,
    Avx512,
}

impl Isa {
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Isa::Avx512;
        }
        Isa::Scalar
    }
}

/// `c [m, n] = a [m, k] . b` for row-major `a` and `c`, with the micro-kernel of `isa`
/// (`Isa::Avx512` only where [`Isa::detect`] returned it; otherwise it falls back to scalar).
pub fn sgemm_packed(
    isa: Isa,
    a: &[f32],
    b: &PackedB,
    c: &mut [f32],
    m: usize,
    scratch: &mut Vec<f32>,
) {
    let (k, n) = (b.k, b.n);
    assert_eq!(
        a.len(),
        m * k,
        "sgemm_packed: a holds {} values, not {m} x {k}",
        a.len()
    );
    assert_eq!(
        c.len(),
        m * n,
        "sgemm_packed: c holds {} values, not {m} x {n}",
        c.len()
    );
    sgemm(
        isa,
        a,
        Mat {
            off: 0,
            rs: k,
            cs: 1,
        },
        b,
        None,
        c,
        (0, n),
        m,
        scratch,
    );
}

/// `c = a [m, k] . b [k, n] (+ bias [n] on every row)` with `a` at `am` in its buffer and
/// row i of `c` at `c[c0 + i * ldc..][..n]` (`(c0, ldc)`).
#[allow(clippy::too_many_arguments)]
pub fn sgemm(
    isa: Isa,
    a: &[f32],
    am: Mat,
    b: &PackedB,
    bias: Option<&[f32]>,
    c: &mut [f32],
    (c0, ldc): (usize, usize),
    m: usize,
    scratch: &mut Vec<f32>,
) {
    let (k, n) = (b.k, b.n);
    if m == 0 || n == 0 {
        return;
    }
    assert!(
        am.off + (m - 1) * am.rs + k.saturating_sub(1) * am.cs < a.len().max(1),
        "sgemm: a too short"
    );
    assert!(c0 + (m - 1) * ldc + n <= c.len(), "sgemm: c too short");
    assert!(
        bias.is_none_or(|v| v.len() >= n),
        "sgemm: bias shorter than n"
    );
    let isa = if isa == Isa::Avx512 && Isa::detect() == Isa::Avx512 {
        Isa::Avx512
    } else {
        Isa::Scalar
    };
    if k == 0 {
        for i in 0..m {
            let row = &mut c[c0 + i * ldc..c0 + i * ldc + n];
            match bias {
                Some(v) => row.copy_from_slice(&v[..n]),
                None => row.fill(0.0),
            }
        }
        return;
    }
    // The kernels read NR values per panel: a bias not already padded to whole panels (as
    // `StridedMatMul` stores it at load) is padded here.
    let padded: Vec<f32>;
    let bias = match bias {
        Some(v) if v.len() < b.panels() * NR => {
            padded = v
                .iter()
                .copied()
                .chain(std::iter::repeat(0.0))
                .take(b.panels() * NR)
                .collect();
            Some(&padded[..])
        }
        other => other,
    };
    for k0 in (0..k).step_by(KC) {
        let kc = KC.min(k - k0);
        let first = k0 == 0;
        for m0 in (0..m).step_by(MC) {
            let mc = MC.min(m - m0);
            pack_a(a, am, (m0, mc), (k0, kc), scratch);
            for p in 0..b.panels() {
                let bp = b.panel(k0, p);
                let cols = NR.min(n - p * NR);
                for ip in 0..mc.div_ceil(MR) {
                    let rows = MR.min(mc - ip * MR);
                    let ap = &scratch[ip * kc * MR..(ip + 1) * kc * MR];
                    let tile = Tile {
                        off: c0 + (m0 + ip * MR) * ldc + p * NR,
                        ldc,
                        rows,
                        cols,
                        first,
                        bias: bias.filter(|_| first).map(|v| &v[p * NR..(p + 1) * NR]),
                    };
                    match isa {
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: AVX-512F was detected just above; `ap` holds kc * MR values,
                        // `bp` kc * NR, and the tile's rows x cols elements of `c` are in
                        // bounds (checked inside before any access).
                        Isa::Avx512 => unsafe { avx512::kernel(kc, ap, bp, c, tile) },
                        _ => kernel_scalar(kc, ap, bp, c, tile),
                    }
                }
            }
        }
    }
}

/// Where a micro-kernel's MR x NR result goes in `c`: rows / cols actually stored, whether
/// it overwrites (first k-block) or accumulates, and the NR bias values added to every row
/// (first k-block only).
#[derive(Debug, Clone, Copy)]
struct Tile<'b> {
    off: usize,
    ldc: usize,
    rows: usize,
    cols: usize,
    first: bool,
    bias: Option<&'b [f32]>,
}

/// The scalar reference micro-kernel (same packing, same order of additions per k-block).
fn kernel_scalar(kc: usize, ap: &[f32], bp: &[f32], c: &mut [f32], t: Tile) {
    let mut acc = [[0f32; NR]; MR];
    for kk in 0..kc {
        let b = &bp[kk * NR..(kk + 1) * NR];
        for (r, acc_r) in acc.iter_mut().enumerate() {
            let a = ap[kk * MR + r];
            for (x, &bv) in acc_r.iter_mut().zip(b) {
                *x = a.mul_add(bv, *x);
            }
        }
    }
    for (r, acc_r) in acc.iter().enumerate().take(t.rows) {
        let row = &mut c[t.off + r * t.ldc..t.off + r * t.ldc + t.cols];
        for (j, (dst, &v)) in row.iter_mut().zip(acc_r).enumerate() {
            *dst = if t.first {
                v + t.bias.map_or(0.0, |b| b[j])
            } else {
                *dst + v
            };
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Tile, MR, NR};
    use std::arch::x86_64::*;

    /// The 14 x 32 micro-kernel: per k, two 16-lane weight vectors and 14 broadcast
    /// activations into 28 accumulators (fused multiply-add, as `kernel_scalar`'s
    /// `mul_add`), then a masked store / accumulate of the tile.
    ///
    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn kernel(kc: usize, ap: &[f32], bp: &[f32], c: &mut [f32], t: Tile) {
        assert!(ap.len() >= kc * MR && bp.len() >= kc * NR);
        assert!(t.rows <= MR && t.cols <= NR && t.rows > 0 && t.cols > 0);
        assert!(t.off + (t.rows - 1) * t.ldc + t.cols <= c.len());
        assert!(t.bias.is_none_or(|b| b.len() >= NR));
        let mut acc = [[_mm512_setzero_ps(); 2]; MR];
        let a = ap.as_ptr();
        let b = bp.as_ptr();
        for kk in 0..kc {
            // SAFETY (all raw reads): kk < kc and the asserts above bound every offset.
            let b0 = unsafe { _mm512_loadu_ps(b.add(kk * NR)) };
            let b1 = unsafe { _mm512_loadu_ps(b.add(kk * NR + 16)) };
            let ar = unsafe { a.add(kk * MR) };
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let x = _mm512_set1_ps(unsafe { *ar.add(r) });
                acc_r[0] = _mm512_fmadd_ps(x, b0, acc_r[0]);
                acc_r[1] = _mm512_fmadd_ps(x, b1, acc_r[1]);
            }
        }
        let mask = |n: usize| -> __mmask16 {
            if n >= 16 {
                0xffff
            } else {
                ((1u32 << n) - 1) as u16
            }
        };
        let (m0, m1) = (mask(t.cols), mask(t.cols.saturating_sub(16)));
        // SAFETY: the bias slice holds NR values (asserted above).
        let bias = t.bias.map(|b| unsafe {
            (
                _mm512_loadu_ps(b.as_ptr()),
                _mm512_loadu_ps(b.as_ptr().add(16)),
            )
        });
        let cp = c.as_mut_ptr();
        for (r, acc_r) in acc.iter().enumerate().take(t.rows) {
            // SAFETY: lanes outside the masks are neither read nor written; the lanes inside
            // are the first `cols` elements of row r, in bounds by the assert above.
            unsafe {
                let p = cp.add(t.off + r * t.ldc);
                let (mut v0, mut v1) = (acc_r[0], acc_r[1]);
                if !t.first {
                    v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(m0, p));
                    v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(m1, p.add(16)));
                } else if let Some((b0, b1)) = bias {
                    v0 = _mm512_add_ps(v0, b0);
                    v1 = _mm512_add_ps(v1, b1);
                }
                _mm512_mask_storeu_ps(p, m0, v0);
                _mm512_mask_storeu_ps(p.add(16), m1, v1);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::kernels::testing::{naive, noise, SHAPES};

    #[test]
    fn scalar_matches_naive_product() {
        for (i, &(m, k, n)) in SHAPES.iter().enumerate() {
            let (a, b) = (noise(m * k, i as u32), noise(k * n, 100 + i as u32));
            let want = naive(&a, &b, m, k, n);
            let mut c = vec![f32::NAN; m * n];
            sgemm_packed(
                Isa::Scalar,
                &a,
                &PackedB::new(&b, k, n),
                &mut c,
                m,
                &mut Vec::new(),
            );
            for (x, y) in c.iter().zip(&want) {
                assert!(
                    (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                    "{m}x{k}x{n}: {x} vs {y}"
                );
            }
        }
    }

    /// The AVX-512 kernel against the scalar kernel: same packing and order of fused
    /// multiply-adds, so bit-identical.
    #[test]
    fn avx512_matches_scalar_kernel() {
        if Isa::detect() != Isa::Avx512 {
            eprintln!("no AVX-512 on this CPU: only the scalar kernel is tested");
            return;
        }
        for (i, &(m, k, n)) in SHAPES.iter().enumerate() {
            let (a, b) = (noise(m * k, i as u32), noise(k * n, 100 + i as u32));
            let pb = PackedB::new(&b, k, n);
            let (mut c0, mut c1) = (vec![f32::NAN; m * n], vec![f32::NAN; m * n]);
            sgemm_packed(Isa::Scalar, &a, &pb, &mut c0, m, &mut Vec::new());
            sgemm_packed(Isa::Avx512, &a, &pb, &mut c1, m, &mut Vec::new());
            assert_eq!(c0, c1, "{m}x{k}x{n}");
            // With a bias, into a wider output (row stride n + 3).
            let bias = noise(n, 9);
            let am = Mat {
                off: 0,
                rs: k,
                cs: 1,
            };
            let (mut d0, mut d1) = (vec![f32::NAN; m * (n + 3)], vec![f32::NAN; m * (n + 3)]);
            sgemm(
                Isa::Scalar,
                &a,
                am,
                &pb,
                Some(&bias),
                &mut d0,
                (0, n + 3),
                m,
                &mut Vec::new(),
            );
            sgemm(
                Isa::Avx512,
                &a,
                am,
                &pb,
                Some(&bias),
                &mut d1,
                (0, n + 3),
                m,
                &mut Vec::new(),
            );
            for i in 0..m {
                let (r0, r1) = (
                    &d0[i * (n + 3)..i * (n + 3) + n],
                    &d1[i * (n + 3)..i * (n + 3) + n],
                );
                assert_eq!(r0, r1, "{m}x{k}x{n} row {i}");
                for j in 0..n {
                    // The bias joins the first k-block's sum: equal up to rounding.
                    let want = c0[i * n + j] + bias[j];
                    assert!(
                        (r0[j] - want).abs() <= 1e-5 * (1.0 + want.abs()),
                        "bias added once"
                    );
                }
                assert!(
                    d1[i * (n + 3) + n..(i + 1) * (n + 3)]
                        .iter()
                        .all(|v| v.is_nan()),
                    "row padding untouched"
                );
            }
        }
    }
}
