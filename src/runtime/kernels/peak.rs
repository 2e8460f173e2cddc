//! The CPU's measured f32 FMA peak on one core: independent fused multiply-add chains on
//! registers only (no memory traffic), the roofline every graph's speed is quoted against
//! (`pointst3r info --bench`).

use std::time::{Duration, Instant};

use super::sgemm::Isa;

/// Independent accumulator chains: enough to cover FMA latency x pipes on the CPUs we target
/// (Zen 2: 5 cycles x 2 pipes; Sapphire Rapids: 4 x 2) and to fit 16 ymm registers.
const CHAINS: usize = 12;

/// `iters` steps of `CHAINS` vector FMAs on the `isa`'s widest registers; returns a value
/// that depends on every chain (so nothing is optimised away) and the FLOPs done.
pub fn fma_loop(isa: Isa, iters: usize) -> (f32, f64) {
    let isa = if isa.available() { isa } else { Isa::Scalar };
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `available` checked the features just above.
        Isa::Avx512 => (unsafe { x86::loop512(iters) }, (iters * CHAINS * 32) as f64),
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2 => (unsafe { x86::loop256(iters) }, (iters * CHAINS * 16) as f64),
        _ => (scalar_loop(iters), (iters * CHAINS * 2) as f64),
    }
}

fn scalar_loop(iters: usize) -> f32 {
    let mut acc = [0f32; CHAINS];
    let (a, b) = (
        std::hint::black_box(0.999_999f32),
        std::hint::black_box(1e-7f32),
    );
    for _ in 0..iters {
        for x in acc.iter_mut() {
            *x = x.mul_add(a, b);
        }
    }
    acc.iter().sum()
}

/// Best of `rounds` timed runs of about `each` apiece, in GFLOP/s on this thread.
pub fn fma_peak_gflops(isa: Isa, rounds: usize, each: Duration) -> f64 {
    // Calibrate the iteration count to about `each`.
    let mut iters = 1 << 16;
    loop {
        let t = Instant::now();
        std::hint::black_box(fma_loop(isa, iters));
        if t.elapsed() >= each / 4 || iters >= 1 << 34 {
            break;
        }
        iters *= 2;
    }
    iters *= 4;
    let mut best = 0f64;
    for _ in 0..rounds.max(1) {
        let t = Instant::now();
        let (v, flops) = fma_loop(isa, iters);
        let s = t.elapsed().as_secs_f64();
        std::hint::black_box(v);
        best = best.max(flops / s / 1e9);
    }
    best
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::CHAINS;
    use std::arch::x86_64::*;

    /// # Safety
    /// AVX2 and FMA must be available.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn loop256(iters: usize) -> f32 {
        let a = _mm256_set1_ps(std::hint::black_box(0.999_999));
        let b = _mm256_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm256_setzero_ps(); CHAINS];
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm256_fmadd_ps(*x, a, b);
            }
        }
        let mut s = _mm256_setzero_ps();
        for x in acc {
            s = _mm256_add_ps(s, x);
        }
        let mut out = [0f32; 8];
        // SAFETY: `out` holds 8 floats.
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), s) };
        out.iter().sum()
    }

    /// # Safety
    /// AVX-512F must be available.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn loop512(iters: usize) -> f32 {
        let a = _mm512_set1_ps(std::hint::black_box(0.999_999));
        let b = _mm512_set1_ps(std::hint::black_box(1e-7));
        let mut acc = [_mm512_setzero_ps(); CHAINS];
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = _mm512_fmadd_ps(*x, a, b);
            }
        }
        let mut s = _mm512_setzero_ps();
        for x in acc {
            s = _mm512_add_ps(s, x);
        }
        _mm512_reduce_add_ps(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every variant computes the same recurrence: x <- x * a + b from 0, CHAINS times
    /// per lane, so their sums agree with the scalar loop's (per lane) up to the lane count.
    #[test]
    fn loops_compute_the_recurrence() {
        let n = 1000;
        let (s, flops) = fma_loop(Isa::Scalar, n);
        assert_eq!(flops, (n * CHAINS * 2) as f64);
        // closed form of the recurrence per chain: b (1 - a^n) / (1 - a)
        let (a, b) = (0.999_999f64, 1e-7f64);
        let want = CHAINS as f64 * b * (1.0 - a.powi(n as i32)) / (1.0 - a);
        assert!((s as f64 - want).abs() < 1e-3 * want, "{s} vs {want}");
        for (isa, lanes) in [(Isa::Avx2, 8.0), (Isa::Avx512, 16.0)] {
            if !isa.available() {
                continue;
            }
            let (v, f) = fma_loop(isa, n);
            assert_eq!(f, flops * lanes);
            assert!(
                (v as f64 - lanes * s as f64).abs() < 1e-3 * lanes * want,
                "{isa:?}: {v}"
            );
        }
    }

    #[test]
    fn peak_is_positive() {
        assert!(fma_peak_gflops(Isa::detect(), 1, Duration::from_millis(5)) > 0.0);
    }
}
