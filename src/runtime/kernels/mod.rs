//! Our compute kernels: plain functions over slices, each ISA variant beside its scalar
//! reference, dispatched by [`sgemm::Isa`]. Nothing here knows tract; the operators that wrap
//! these kernels for tract's graphs are in [`super::ops`].

pub mod i8gemm;
pub mod peak;
pub mod quant;
pub mod sgemm;
pub mod softmax;

/// Deterministic test data shared by the kernels' and the ops' tests.
#[cfg(test)]
pub(crate) mod testing {
    pub(crate) fn noise(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s % 2001) as f32 / 1000.0 - 1.0
            })
            .collect()
    }

    pub(crate) fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut c = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k)
                    .map(|kk| f64::from(a[i * k + kk]) * f64::from(b[kk * n + j]))
                    .sum::<f64>() as f32;
            }
        }
        c
    }

    /// Shapes with every tail: m not a multiple of MR or MC, k not of KC, n not of NR.
    pub(crate) const SHAPES: [(usize, usize, usize); 8] = [
        (1, 1, 1),
        (6, 40, 20),
        (11, 17, 56),
        (5, 3, 7),
        (13, 257, 33),
        (37, 300, 45),
        (400, 512, 64),
        (14, 256, 32),
    ];

    pub(crate) fn noise64(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(1);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
            })
            .collect()
    }
}
