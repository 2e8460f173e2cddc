//! f32 matrix products over slices: our own cache-blocked AVX-512 and AVX2 + FMA kernels and
//! their scalar reference (the op that swaps them in for tract's is
//! [`crate::runtime::ops::matmul`]). Both vector kernels use the same packing and give the
//! scalar kernel's bits; the AVX2 one computes each 14 x 32 tile in six register sub-tiles.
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
/// K-block on AVX-512 CPUs: a KC x NR weight panel is 32 KiB and a KC x MR activation panel
/// 14 KiB, together in a 48 KiB L1 (Sapphire Rapids). [`kc_for`] picks per ISA.
pub const KC: usize = 256;
/// K-block elsewhere: 16 + 7 KiB, inside a 32 KiB L1 (Zen 2, Skylake client, most ARM cores).
pub const KC_SMALL_L1: usize = 128;

/// The largest block of at most `max` rows that splits `k` into equal blocks (the last one
/// shorter by less than the block count).
pub fn even_kc(k: usize, max: usize) -> usize {
    let blocks = k.div_ceil(max.max(1)).max(1);
    k.div_ceil(blocks).max(1)
}

/// The K-block [`PackedB`] packs for on the CPU the kernels of `isa` run on.
pub fn kc_for(isa: Isa) -> usize {
    match isa {
        Isa::Avx512 => KC,
        _ => KC_SMALL_L1,
    }
}
/// Activation rows per block (28 micro-panels): an MC x KC block is 392 KiB (L2).
pub const MC: usize = 392;

/// `B [k, n]` packed: per k-block of `kc` rows (the last may be shorter), per NR-column
/// panel, `kc x NR` values, row after row (columns past `n` are zero).
#[derive(Debug, Clone)]
pub struct PackedB {
    pub k: usize,
    pub n: usize,
    /// The K-block (rows per panel), [`kc_for`] this CPU unless packed with [`PackedB::with_kc`].
    pub kc: usize,
    pub(crate) data: Vec<f32>,
}

impl PackedB {
    /// Packs the row-major `b [k, n]` with this CPU's K-block, evened out over `k` (k = 288
    /// on a 128 K-block: three blocks of 96, not 128 + 128 + 32).
    pub fn new(b: &[f32], k: usize, n: usize) -> PackedB {
        PackedB::with_kc(b, k, n, even_kc(k, kc_for(Isa::detect())))
    }

    /// Packs the row-major `b [k, n]` with K-blocks of `kc` rows (any `kc` > 0 gives the same
    /// products; it only moves the cache blocking).
    pub fn with_kc(b: &[f32], k: usize, n: usize, kc: usize) -> PackedB {
        assert_eq!(
            b.len(),
            k * n,
            "PackedB::new: {} values for {k} x {n}",
            b.len()
        );
        assert!(kc > 0, "PackedB: a K-block of 0 rows");
        let mut p = PackedB::empty(k, n);
        p.kc = kc;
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
            kc: even_kc(k, kc_for(Isa::detect())),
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
        for k0 in (0..k).step_by(self.kc) {
            let kc = self.kc.min(k - k0);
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
        let kc = self.kc.min(self.k - k0);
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
    /// AVX2 + FMA (16 ymm registers): the same packing, each 14 x 32 tile as 5 + 5 + 4 rows
    /// by two 16-column halves.
    Avx2,
    Avx512,
    /// aarch64 NEON (32 q registers): the same packing, each 14 x 32 tile as 5 + 5 + 4 rows by
    /// two 16-column halves of four 4-lane vectors. Not picked by [`Isa::detect`] unless
    /// `POINTST3R_NEON_MATMUL=1`: it is tested under QEMU (bit-identical to the scalar kernel)
    /// but its speed against tract's hand-written aarch64 kernels is not measured yet.
    Neon,
}

impl Isa {
    /// The widest kernel this CPU runs: AVX-512F, else AVX2 with FMA, else scalar; on aarch64
    /// NEON only with `POINTST3R_NEON_MATMUL=1` (see [`Isa::Neon`]).
    pub fn detect() -> Isa {
        #[cfg(target_arch = "aarch64")]
        {
            if std::env::var_os("POINTST3R_NEON_MATMUL").is_some_and(|v| v != "0") {
                return Isa::Neon;
            }
        }
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx2;
            }
        }
        Isa::Scalar
    }

    /// Whether this CPU runs `self`'s kernels (an AVX-512 CPU also runs the AVX2 ones).
    pub fn available(self) -> bool {
        match self {
            Isa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            // NEON is part of every aarch64 CPU.
            Isa::Neon => cfg!(target_arch = "aarch64"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The name `pointst3r info` prints.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2+fma",
            Isa::Avx512 => "avx512f",
            Isa::Neon => "neon",
        }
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
    let isa = if isa.available() { isa } else { Isa::Scalar };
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
    for k0 in (0..k).step_by(b.kc) {
        let kc = b.kc.min(k - k0);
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
                        #[cfg(target_arch = "x86_64")]
                        // SAFETY: AVX2 and FMA were detected just above (`available`); the
                        // same bounds as the AVX-512 kernel, checked inside.
                        Isa::Avx2 => unsafe { avx2::kernel(kc, ap, bp, c, tile) },
                        #[cfg(target_arch = "aarch64")]
                        // SAFETY: NEON is part of every aarch64 CPU; the same bounds as the
                        // AVX-512 kernel, checked inside.
                        Isa::Neon => unsafe { neon::kernel(kc, ap, bp, c, tile) },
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

/// Rows of the three sub-tiles the AVX2 and NEON kernels split an MR = 14 row micro-panel
/// into: 5 x 16 columns take 10 of AVX2's 16 ymm registers (20 of NEON's 32 q registers) as
/// accumulators, enough independent chains to cover the FMA latency, beside the weights and
/// the broadcast activation.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
const SPLIT: [(usize, usize); 3] = [(0, 5), (5, 5), (10, 4)];

/// The sub-tiles (first row, rows, 16-column half) of `t` that hold some of its rows and
/// columns, after checking the bounds every micro-kernel relies on.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
fn sub_tiles(
    kc: usize,
    ap: &[f32],
    bp: &[f32],
    c: &[f32],
    t: &Tile,
) -> impl Iterator<Item = (usize, usize, usize)> {
    assert!(ap.len() >= kc * MR && bp.len() >= kc * NR);
    assert!(t.rows <= MR && t.cols <= NR && t.rows > 0 && t.cols > 0);
    assert!(t.off + (t.rows - 1) * t.ldc + t.cols <= c.len());
    assert!(t.bias.is_none_or(|b| b.len() >= NR));
    let (rows, cols) = (t.rows, t.cols);
    SPLIT
        .into_iter()
        .filter(move |&(r0, _)| r0 < rows)
        .flat_map(move |(r0, n)| {
            (0..2)
                .filter(move |h| 16 * h < cols)
                .map(move |h| (r0, n, h))
        })
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{sub_tiles, Tile, MR, NR};
    use std::arch::x86_64::*;

    /// The 14 x 32 tile of [`super::kernel_scalar`] on AVX2 + FMA: each of its 5 + 5 + 4 row
    /// sub-tiles by each 16-column half, all with the same fused multiply-adds in the same
    /// k order as the scalar kernel (so bit-identical to it).
    ///
    /// # Safety
    /// AVX2 and FMA must be available.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn kernel(kc: usize, ap: &[f32], bp: &[f32], c: &mut [f32], t: Tile) {
        for (r0, n, h) in sub_tiles(kc, ap, bp, c, &t) {
            // SAFETY: AVX2 + FMA (this function's contract); r0 < rows and `sub_tiles`
            // checked the bounds of every offset `sub` forms.
            unsafe {
                match n {
                    5 => sub::<5>(kc, ap, bp, c, &t, r0, h),
                    _ => sub::<4>(kc, ap, bp, c, &t, r0, h),
                }
            }
        }
    }

    /// Rows `r0..r0 + R` (those below `t.rows`) by columns `16h..16h + 16` (those below
    /// `t.cols`) of the tile.
    ///
    /// # Safety
    /// AVX2 and FMA; the bounds `sub_tiles` checks.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn sub<const R: usize>(
        kc: usize,
        ap: &[f32],
        bp: &[f32],
        c: &mut [f32],
        t: &Tile,
        r0: usize,
        h: usize,
    ) {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        let a = ap.as_ptr();
        let b = bp.as_ptr();
        for kk in 0..kc {
            // SAFETY (all raw reads): kk < kc, r0 + R <= MR, 16h + 16 <= NR, and ap / bp
            // hold kc * MR / kc * NR values.
            let (b0, b1, ar) = unsafe {
                let bk = b.add(kk * NR + 16 * h);
                (
                    _mm256_loadu_ps(bk),
                    _mm256_loadu_ps(bk.add(8)),
                    a.add(kk * MR + r0),
                )
            };
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let x = _mm256_set1_ps(unsafe { *ar.add(r) });
                acc_r[0] = _mm256_fmadd_ps(x, b0, acc_r[0]);
                acc_r[1] = _mm256_fmadd_ps(x, b1, acc_r[1]);
            }
        }
        let cols = (t.cols - 16 * h).min(16);
        let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let mask = |n: usize| _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), lanes);
        let (n0, n1) = (cols.min(8), cols.saturating_sub(8));
        let (m0, m1) = (mask(n0), mask(n1));
        // SAFETY: the bias slice holds NR values (checked by `sub_tiles`).
        let bias = t.bias.map(|bv| unsafe {
            let p = bv.as_ptr().add(16 * h);
            (_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8)))
        });
        let cp = c.as_mut_ptr();
        for (r, acc_r) in acc.iter().enumerate().take(t.rows - r0) {
            // SAFETY: row r0 + r < rows; lanes outside the masks are neither read nor written
            // and the lanes inside are among the first `cols` elements of the row, in bounds
            // by `sub_tiles`'s check.
            unsafe {
                let p = cp.add(t.off + (r0 + r) * t.ldc + 16 * h);
                let (mut v0, mut v1) = (acc_r[0], acc_r[1]);
                if !t.first {
                    v0 = _mm256_add_ps(v0, _mm256_maskload_ps(p, m0));
                    v1 = _mm256_add_ps(v1, _mm256_maskload_ps(p.add(8), m1));
                } else if let Some((b0, b1)) = bias {
                    v0 = _mm256_add_ps(v0, b0);
                    v1 = _mm256_add_ps(v1, b1);
                }
                if n0 == 8 {
                    _mm256_storeu_ps(p, v0);
                } else {
                    _mm256_maskstore_ps(p, m0, v0);
                }
                if n1 == 8 {
                    _mm256_storeu_ps(p.add(8), v1);
                } else if n1 > 0 {
                    _mm256_maskstore_ps(p.add(8), m1, v1);
                }
            }
        }
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::{sub_tiles, Tile, MR, NR};
    use std::arch::aarch64::*;

    /// The 14 x 32 tile of [`super::kernel_scalar`] on NEON: each 5 + 5 + 4 row sub-tile by
    /// each 16-column half (four 4-lane vectors), with the same fused multiply-adds
    /// (`vfmaq_f32`) in the same k order as the scalar kernel (so bit-identical to it).
    ///
    /// # Safety
    /// NEON (every aarch64 CPU); the bounds are checked by `sub_tiles`.
    #[target_feature(enable = "neon")]
    pub unsafe fn kernel(kc: usize, ap: &[f32], bp: &[f32], c: &mut [f32], t: Tile) {
        for (r0, n, h) in sub_tiles(kc, ap, bp, c, &t) {
            // SAFETY: NEON (this function's contract); r0 < rows and `sub_tiles` checked the
            // bounds of every offset `sub` forms.
            unsafe {
                match n {
                    5 => sub::<5>(kc, ap, bp, c, &t, r0, h),
                    _ => sub::<4>(kc, ap, bp, c, &t, r0, h),
                }
            }
        }
    }

    /// Rows `r0..r0 + R` (those below `t.rows`) by columns `16h..16h + 16` (those below
    /// `t.cols`) of the tile.
    ///
    /// # Safety
    /// NEON; the bounds `sub_tiles` checks.
    #[inline]
    #[target_feature(enable = "neon")]
    unsafe fn sub<const R: usize>(
        kc: usize,
        ap: &[f32],
        bp: &[f32],
        c: &mut [f32],
        t: &Tile,
        r0: usize,
        h: usize,
    ) {
        let mut acc = [[vdupq_n_f32(0.0); 4]; R];
        let a = ap.as_ptr();
        let b = bp.as_ptr();
        for kk in 0..kc {
            // SAFETY (all raw reads): kk < kc, r0 + R <= MR, 16h + 16 <= NR, and ap / bp
            // hold kc * MR / kc * NR values.
            let (bv, ar) = unsafe {
                let bk = b.add(kk * NR + 16 * h);
                (
                    [
                        vld1q_f32(bk),
                        vld1q_f32(bk.add(4)),
                        vld1q_f32(bk.add(8)),
                        vld1q_f32(bk.add(12)),
                    ],
                    a.add(kk * MR + r0),
                )
            };
            for (r, acc_r) in acc.iter_mut().enumerate() {
                let x = vdupq_n_f32(unsafe { *ar.add(r) });
                for (q, &bq) in acc_r.iter_mut().zip(&bv) {
                    // acc + b * x, fused: `x.mul_add(b, acc)` of the scalar kernel.
                    *q = vfmaq_f32(*q, bq, x);
                }
            }
        }
        let cols = (t.cols - 16 * h).min(16);
        let cp = c.as_mut_ptr();
        for (r, acc_r) in acc.iter().enumerate().take(t.rows - r0) {
            let row = t.off + (r0 + r) * t.ldc + 16 * h;
            for (q, &v) in acc_r.iter().enumerate() {
                let j0 = 4 * q;
                if j0 >= cols {
                    break;
                }
                let mut v = v;
                // SAFETY: lanes j0..j0 + n of the row are among its first `cols` elements, in
                // bounds by `sub_tiles`'s check; the bias slice holds NR values.
                unsafe {
                    let p = cp.add(row + j0);
                    let n = (cols - j0).min(4);
                    if n == 4 {
                        if !t.first {
                            v = vaddq_f32(v, vld1q_f32(p));
                        } else if let Some(bias) = t.bias {
                            v = vaddq_f32(v, vld1q_f32(bias.as_ptr().add(16 * h + j0)));
                        }
                        vst1q_f32(p, v);
                    } else {
                        let mut lanes = [0f32; 4];
                        vst1q_f32(lanes.as_mut_ptr(), v);
                        for (l, &x) in lanes.iter().enumerate().take(n) {
                            let dst = p.add(l);
                            *dst = if !t.first {
                                *dst + x
                            } else {
                                x + t.bias.map_or(0.0, |b| b[16 * h + j0 + l])
                            };
                        }
                    }
                }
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
        if !Isa::Avx512.available() {
            eprintln!("no AVX-512 on this CPU: its kernel is not tested here");
            return;
        }
        vector_matches_scalar(Isa::Avx512);
    }

    /// The AVX2 kernel against the scalar kernel, bit for bit (runs on every x86-64 CPU
    /// since Haswell / Zen, AVX-512 ones included).
    #[test]
    fn avx2_matches_scalar_kernel() {
        if !Isa::Avx2.available() {
            eprintln!("no AVX2 + FMA on this CPU: its kernel is not tested here");
            return;
        }
        vector_matches_scalar(Isa::Avx2);
    }

    /// The NEON kernel against the scalar kernel, bit for bit (aarch64: under QEMU by
    /// `scripts/test-aarch64.sh`).
    #[cfg(target_arch = "aarch64")]
    #[test]
    fn neon_matches_scalar_kernel() {
        assert!(Isa::Neon.available());
        vector_matches_scalar(Isa::Neon);
    }

    #[test]
    fn even_k_blocks() {
        assert_eq!(even_kc(288, 128), 96);
        assert_eq!(even_kc(256, 128), 128);
        assert_eq!(even_kc(1024, 256), 256);
        assert_eq!(even_kc(100, 128), 100);
        assert_eq!(even_kc(257, 256), 129);
        assert_eq!(even_kc(0, 128), 1);
        for k in 1..600 {
            let kc = even_kc(k, 128);
            assert!(
                kc <= 128 && k.div_ceil(kc) == k.div_ceil(128),
                "k {k}: kc {kc}"
            );
        }
    }

    #[test]
    fn detect_picks_an_available_kernel() {
        assert!(Isa::detect().available());
        assert!(Isa::Scalar.available());
        if Isa::detect() == Isa::Avx512 {
            assert!(Isa::Avx2.available());
        }
    }

    fn vector_matches_scalar(isa: Isa) {
        for kc in [KC, KC_SMALL_L1, 7] {
            vector_matches_scalar_kc(isa, kc);
        }
    }

    fn vector_matches_scalar_kc(isa: Isa, kc: usize) {
        for (i, &(m, k, n)) in SHAPES.iter().enumerate() {
            let (a, b) = (noise(m * k, i as u32), noise(k * n, 100 + i as u32));
            let pb = PackedB::with_kc(&b, k, n, kc);
            let (mut c0, mut c1) = (vec![f32::NAN; m * n], vec![f32::NAN; m * n]);
            sgemm_packed(Isa::Scalar, &a, &pb, &mut c0, m, &mut Vec::new());
            sgemm_packed(isa, &a, &pb, &mut c1, m, &mut Vec::new());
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
                isa,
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
