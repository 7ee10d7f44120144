//! The one instruction-set dispatch of crosta's kernels: what this CPU can run (detected
//! once), capped by `CROSTA_ISA=scalar|avx2|avx512|amx` or [`set_cap`], and the name of the
//! path in use for bench rows ([`isa_name`]).
//!
//! The levels are ordered, `Scalar < Avx2 < Avx512 < Amx`; the active level is
//! `min(cap, detected)`, so a cap can only lower the path: a cap above the CPU never runs
//! instructions it lacks (it prints a one-line warning once and stays at the detected
//! level). An unknown `CROSTA_ISA` value is ignored by the library with a one-line warning;
//! the `crosta` binary refuses it up front ([`env_cap`] returns the error). `CROSTA_NO_AMX=1`
//! (older switch) is the same as a cap of `avx512`.
//!
//! The cap is process-wide and may change between kernel calls (tests loop over levels);
//! each kernel call reads it once. Layers that pre-pack weights for one path (AMX tiles)
//! choose it when they are built.

use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::OnceLock;

/// A kernel path, from the portable loops up to the AMX tile unit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Isa {
    /// Portable loops (the x86-64 baseline, SSE2, as the compiler vectorizes them).
    Scalar,
    /// AVX2 + FMA kernels (16 ymm registers).
    Avx2,
    /// AVX-512F kernels (32 zmm registers).
    Avx512,
    /// AVX-512 plus AMX-BF16 tiles for the bf16 step linears (needs the OS grant too).
    Amx,
}

impl Isa {
    /// Every level, lowest first.
    pub const ALL: [Isa; 4] = [Isa::Scalar, Isa::Avx2, Isa::Avx512, Isa::Amx];

    /// The `CROSTA_ISA` spelling: `scalar`, `avx2`, `avx512` or `amx`.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
            Isa::Amx => "amx",
        }
    }

    /// Parses a [`Self::name`] (case-insensitive, surrounding blanks ignored).
    pub fn parse(s: &str) -> Option<Isa> {
        let s = s.trim().to_ascii_lowercase();
        Isa::ALL.into_iter().find(|i| i.name() == s)
    }

    /// Whether this CPU (and, for AMX, the OS) can run the path.
    pub fn available(self) -> bool {
        self <= detected()
    }

    /// The SIMD path of the vector (non-tile) kernels at this level: AMX machines run their
    /// f32 kernels on AVX-512.
    pub fn vector(self) -> Isa {
        self.min(Isa::Avx512)
    }

    fn from_u8(v: u8) -> Isa {
        Isa::ALL[(v as usize - 1).min(3)]
    }

    fn to_u8(self) -> u8 {
        self as u8 + 1
    }
}

impl std::fmt::Display for Isa {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The best level this CPU supports (probed once): AVX-512F, AVX2 with FMA, and AMX when
/// CPUID reports AMX-BF16 + AMX-TILE and Linux grants the tile state.
pub fn detected() -> Isa {
    static DETECTED: OnceLock<Isa> = OnceLock::new();
    *DETECTED.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return if crate::ops::amx::request_tiles() {
                    Isa::Amx
                } else {
                    Isa::Avx512
                };
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                return Isa::Avx2;
            }
        }
        Isa::Scalar
    })
}

/// The active level (0: not read from the environment yet).
static ACTIVE: AtomicU8 = AtomicU8::new(0);

/// The level the kernels use now: `min(cap, detected())`.
#[inline]
pub fn active() -> Isa {
    let v = ACTIVE.load(Ordering::Relaxed);
    if v != 0 {
        return Isa::from_u8(v);
    }
    init_from_env()
}

/// The SIMD path of the vector kernels now (`active().vector()`).
#[inline]
pub fn vector_isa() -> Isa {
    active().vector()
}

/// Whether the vector kernels may use AVX-512 now.
#[inline]
pub fn has_avx512() -> bool {
    active() >= Isa::Avx512
}

/// Name of the active path (`scalar`, `avx2`, `avx512` or `amx`), for bench rows.
pub fn isa_name() -> &'static str {
    active().name()
}

/// The cap `CROSTA_ISA` (and `CROSTA_NO_AMX`) ask for: `Ok(None)` when unset, an error
/// naming the variable and the accepted values when unknown.
pub fn env_cap() -> Result<Option<Isa>, String> {
    let no_amx = std::env::var_os("CROSTA_NO_AMX").is_some_and(|v| v != "0");
    let from_var = match std::env::var("CROSTA_ISA") {
        Ok(s) if s.trim().is_empty() => None,
        Ok(s) => Some(Isa::parse(&s).ok_or_else(|| {
            format!("CROSTA_ISA: unknown level '{s}' (expected scalar, avx2, avx512 or amx)")
        })?),
        Err(std::env::VarError::NotPresent) => None,
        Err(std::env::VarError::NotUnicode(_)) => {
            return Err("CROSTA_ISA: not valid UTF-8 (expected scalar, avx2, avx512 or amx)".into())
        }
    };
    Ok(match (from_var, no_amx) {
        (Some(c), true) => Some(c.min(Isa::Avx512)),
        (None, true) => Some(Isa::Avx512),
        (c, false) => c,
    })
}

/// A one-line note when `cap` asks for more than the CPU has (`None` otherwise).
pub fn cap_note(cap: Isa) -> Option<String> {
    (cap > detected()).then(|| {
        format!(
            "CROSTA_ISA={cap}: this CPU supports up to {}; using {}",
            detected(),
            detected()
        )
    })
}

#[cold]
fn init_from_env() -> Isa {
    let cap = match env_cap() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("warning: {e}; ignored");
            None
        }
    };
    if let Some(note) = cap.and_then(cap_note) {
        eprintln!("warning: {note}");
    }
    let isa = cap.map_or(detected(), |c| c.min(detected()));
    // A concurrent `set_cap` wins over the environment.
    match ACTIVE.compare_exchange(0, isa.to_u8(), Ordering::Relaxed, Ordering::Relaxed) {
        Ok(_) => isa,
        Err(v) => Isa::from_u8(v),
    }
}

/// Caps the kernels at `cap` (clamped to [`detected`]; `None`: back to the detected level,
/// ignoring the environment) and returns the level now active. Process-wide: meant for
/// tests and benches that compare paths, between kernel calls.
pub fn set_cap(cap: Option<Isa>) -> Isa {
    let isa = cap.map_or(detected(), |c| c.min(detected()));
    ACTIVE.store(isa.to_u8(), Ordering::Relaxed);
    isa
}

/// Every level this CPU can run, lowest first (the levels a test loops over).
pub fn available_levels() -> Vec<Isa> {
    Isa::ALL.into_iter().filter(|i| i.available()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_order() {
        for i in Isa::ALL {
            assert_eq!(Isa::parse(i.name()), Some(i));
            assert_eq!(
                Isa::parse(&format!(" {} ", i.name().to_uppercase())),
                Some(i)
            );
        }
        assert_eq!(Isa::parse("avx3"), None);
        assert!(Isa::Scalar < Isa::Avx2 && Isa::Avx2 < Isa::Avx512 && Isa::Avx512 < Isa::Amx);
        assert_eq!(Isa::Amx.vector(), Isa::Avx512);
        assert_eq!(Isa::Avx2.vector(), Isa::Avx2);
        assert!(Isa::Scalar.available());
        assert_eq!(available_levels().last().copied(), Some(detected()));
    }

    #[test]
    fn cap_above_cpu_is_noted_not_taken() {
        assert!(cap_note(Isa::Scalar).is_none());
        assert_eq!(cap_note(Isa::Amx).is_some(), detected() < Isa::Amx);
    }
}
