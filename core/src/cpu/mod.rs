//! The CPU layer: which instruction set the kernels run ([`isa`]: detection once, the
//! `CROSTA_ISA` cap, the name of the path for bench rows), closures and functions compiled
//! at that width ([`simd`]), and the AVX2 + FMA and AVX-512F microkernels ([`avx2`],
//! [`avx512`]) whose weight load is generic (f32, bf16 widened in registers, int8 with
//! per-column scales).

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2;
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512;
#[doc(hidden)]
pub mod hooks;
pub mod isa;
pub mod peak;
pub(crate) mod simd;

pub use isa::{active, available_levels, detected, env_cap, isa_name, set_cap, vector_isa, Isa};
