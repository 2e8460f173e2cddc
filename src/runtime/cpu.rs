//! What this CPU offers the int8 and f16 paths, and the warning a bundle gets when it would
//! run slowly here.

use std::fmt::Write;

/// The tract version this crate is built against (pinned exactly in Cargo.toml).
pub const TRACT_VERSION: &str = "0.23.10";

/// The CPU's model name (`/proc/cpuinfo`), or `unknown CPU`.
pub fn cpu_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|v| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// The CPU features that decide which matmul kernels tract can use.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CpuFeatures {
    pub arch: &'static str,
    pub avx2: bool,
    pub fma: bool,
    pub avx512f: bool,
    pub avx512bw: bool,
    pub avx512vnni: bool,
    pub avxvnni: bool,
    pub amx_int8: bool,
    pub avx512fp16: bool,
    pub neon: bool,
    pub dotprod: bool,
    pub fp16: bool,
}

impl CpuFeatures {
    /// The features of the CPU this runs on.
    pub fn detect() -> Self {
        let mut f = CpuFeatures {
            arch: std::env::consts::ARCH,
            ..Default::default()
        };
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            f.avx2 = has!("avx2");
            f.fma = has!("fma");
            f.avx512f = has!("avx512f");
            f.avx512bw = has!("avx512bw");
            f.avx512vnni = has!("avx512vnni");
            f.avxvnni = has!("avxvnni");
            // AMX-INT8: CPUID leaf 7, EDX bit 25 (`is_x86_feature_detected!("amx-int8")` is
            // not stable yet).
            // `unsafe` is required on the MSRV; newer rustc deems it redundant.
            #[allow(unused_unsafe)]
            // SAFETY: CPUID leaf 7 exists on every CPU with AVX2 and is harmless elsewhere.
            let leaf7 = unsafe { std::arch::x86_64::__cpuid_count(7, 0) };
            f.amx_int8 = leaf7.edx & (1 << 25) != 0;
            f.avx512fp16 = has!("avx512fp16");
        }
        #[cfg(target_arch = "aarch64")]
        {
            use std::arch::is_aarch64_feature_detected as has;
            f.neon = has!("neon");
            f.dotprod = has!("dotprod");
            f.fp16 = has!("fp16");
        }
        f
    }

    /// Whether tract has fast int8 matmul kernels here (VNNI / AMX on x86, dot product on
    /// aarch64). Without them tract's int8 path packs through a slow generic route (0.34 G
    /// multiply-adds/s measured on an AVX2-only CPU, against ~50 for f32).
    pub fn int8_fast(&self) -> bool {
        self.avx512vnni || self.avxvnni || self.amx_int8 || self.dotprod
    }

    /// Whether our own int8 kernel (`i8gemm`: AVX2 / AVX-512BW `vpmaddubsw`) runs here.
    pub fn int8_ours(&self) -> bool {
        self.avx2 || self.avx512bw
    }

    /// The features as one line (`avx2 fma avx512f ...`).
    pub fn summary(&self) -> String {
        let mut s = String::from(self.arch);
        for (on, name) in [
            (self.avx2, "avx2"),
            (self.fma, "fma"),
            (self.avx512f, "avx512f"),
            (self.avx512bw, "avx512bw"),
            (self.avx512vnni, "avx512vnni"),
            (self.avxvnni, "avxvnni"),
            (self.amx_int8, "amx-int8"),
            (self.avx512fp16, "avx512fp16"),
            (self.neon, "neon"),
            (self.dotprod, "dotprod"),
            (self.fp16, "fp16"),
        ] {
            if on {
                let _ = write!(s, " {name}");
            }
        }
        s
    }

    /// The warning for a bundle of `precision` on this CPU, with the alternative to use, or
    /// `None` where it runs as intended.
    pub fn warning_for(&self, precision: &str) -> Option<String> {
        match precision {
            "int8" if !self.int8_fast() && !self.int8_ours() => Some(format!(
                "NOTE: this CPU ({}) has no int8 instructions tract or pointst3r use (VNNI, AMX, \
                 dot product, AVX2, AVX-512BW): the int8 layers run in f32 on dequantised \
                 weights (measured at load), about as fast as the fp32 bundle.",
                self.summary()
            )),
            "fp16" if self.arch == "x86_64" => None, // f16 storage, f32 compute: no slow path.
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn int8_note_only_without_any_int8_kernel() {
        let bare = CpuFeatures {
            arch: "x86_64",
            fma: true,
            ..Default::default()
        };
        let w = bare.warning_for("int8").expect("a note");
        assert!(w.contains("f32") && w.contains("x86_64 fma"), "{w}");
        assert_eq!(bare.warning_for("fp32"), None);
        assert_eq!(bare.warning_for("int8-weights"), None);
        let avx2 = CpuFeatures { avx2: true, ..bare };
        assert!(!avx2.int8_fast() && avx2.int8_ours());
        assert_eq!(avx2.warning_for("int8"), None);
        let vnni = CpuFeatures {
            avx512vnni: true,
            ..bare
        };
        assert_eq!(vnni.warning_for("int8"), None);
        let arm = CpuFeatures {
            arch: "aarch64",
            neon: true,
            dotprod: true,
            ..Default::default()
        };
        assert!(arm.int8_fast());
    }
}
