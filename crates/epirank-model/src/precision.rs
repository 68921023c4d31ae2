//! Numeric precision of inference (issue #13): the RRT's reranking runs in
//! fp32 or in bf16 (every GEMM and the attention on bf16 inputs — the
//! hardware's bf16 units, fp32 accumulation — with the residual stream,
//! layer norms and logits in fp32; see [`crate::rrt::RrtScorer`]).
//!
//! bf16 is fast only where the CPU has bf16 arithmetic (AVX-512 BF16 or
//! AMX-BF16); elsewhere libtorch emulates it, slower than fp32.
//! [`Precision::fast_for`] names bf16 on such CPUs and on CUDA, fp32
//! otherwise. Which commands default to it is decided by the accuracy check
//! `benches/precision.sh` (README, "Performance").

use std::fmt;
use std::str::FromStr;

use tch::{Device, Kind};

/// Precision of the RRT's inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// IEEE single precision throughout (the training precision).
    #[default]
    Fp32,
    /// bfloat16 weights and activations; fp32 accumulation in the kernels.
    Bf16,
}

impl Precision {
    /// The tensor kind of weights and activations.
    pub fn kind(self) -> Kind {
        match self {
            Precision::Fp32 => Kind::Float,
            Precision::Bf16 => Kind::BFloat16,
        }
    }

    /// Whether this is [`Precision::Fp32`] (serde's `skip_serializing_if`).
    pub fn is_fp32(&self) -> bool {
        *self == Precision::Fp32
    }

    /// `"fp32"` or `"bf16"`.
    pub fn name(self) -> &'static str {
        match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        }
    }

    /// bf16 where the device computes it natively (CUDA, or a CPU with
    /// AVX-512 BF16 / AMX-BF16), fp32 otherwise.
    pub fn fast_for(device: Device) -> Precision {
        if device.is_cuda() || cpu_has_bf16() {
            Precision::Bf16
        } else {
            Precision::Fp32
        }
    }

    /// What a user who asked for this precision on `device` should know:
    /// bf16 on a CPU without native bf16 arithmetic is emulated — measured
    /// 2.4× slower than fp32 per RRT training step on an AVX-512 Xeon
    /// without AVX-512 BF16 — and its rounding differs from a native bf16
    /// machine's, so runs made there do not match them. `None` otherwise.
    pub fn emulation_warning(self, device: Device) -> Option<String> {
        emulation_warning(self, device.is_cuda(), cpu_has_bf16())
    }
}

fn emulation_warning(p: Precision, cuda: bool, native_bf16: bool) -> Option<String> {
    (p == Precision::Bf16 && !cuda && !native_bf16).then(|| {
        "bf16 was asked for, but this CPU has no native bf16 arithmetic (no avx512_bf16 or amx_bf16 in /proc/cpuinfo): libtorch emulates it, several times slower than fp32, and its numbers differ from a bf16 machine's; leave --precision out (fp32 here) unless you mean to reproduce that".to_string()
    })
}

impl fmt::Display for Precision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "fp32" | "float32" | "f32" => Ok(Precision::Fp32),
            "bf16" | "bfloat16" => Ok(Precision::Bf16),
            other => Err(format!("unknown precision {other:?}: use fp32 or bf16")),
        }
    }
}

/// Whether a CPU flag line (`/proc/cpuinfo`'s `flags`) names native bf16
/// arithmetic.
fn flags_have_bf16(flags: &str) -> bool {
    flags
        .split_whitespace()
        .any(|f| f == "avx512_bf16" || f == "amx_bf16")
}

/// Whether this CPU has native bf16 arithmetic (AVX-512 BF16 or AMX-BF16),
/// read once from `/proc/cpuinfo` (false where it cannot be read).
pub fn cpu_has_bf16() -> bool {
    static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *HAS.get_or_init(|| {
        std::fs::read_to_string("/proc/cpuinfo")
            .map(|s| {
                s.lines()
                    .filter(|l| l.starts_with("flags"))
                    .any(flags_have_bf16)
            })
            .unwrap_or(false)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_both_names_and_refuses_others() {
        assert_eq!("fp32".parse::<Precision>().unwrap(), Precision::Fp32);
        assert_eq!("BF16".parse::<Precision>().unwrap(), Precision::Bf16);
        assert!("fp16"
            .parse::<Precision>()
            .unwrap_err()
            .contains("fp32 or bf16"));
        assert_eq!(Precision::Bf16.to_string(), "bf16");
    }

    #[test]
    fn emulated_bf16_is_warned_about_only_where_it_is_emulated() {
        let w = emulation_warning(Precision::Bf16, false, false).expect("emulated bf16");
        assert!(
            w.contains("no native bf16") && w.contains("--precision"),
            "{w}"
        );
        assert!(emulation_warning(Precision::Bf16, false, true).is_none());
        assert!(emulation_warning(Precision::Bf16, true, false).is_none());
        assert!(emulation_warning(Precision::Fp32, false, false).is_none());
    }

    #[test]
    fn bf16_flags_are_recognised_exactly() {
        assert!(flags_have_bf16("flags : fpu avx512f avx512_bf16 sse"));
        assert!(flags_have_bf16("flags : amx_bf16 amx_tile"));
        assert!(!flags_have_bf16("flags : fpu avx512f avx512bw"));
        assert!(!flags_have_bf16("flags : avx512_bf16x"));
        assert_eq!(
            Precision::fast_for(Device::Cpu) == Precision::Bf16,
            cpu_has_bf16()
        );
    }
}
