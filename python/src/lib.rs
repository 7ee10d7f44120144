//! `crosta-py`: the `crosta` Python extension module (pyo3 + maturin; `pip install ./python`).
//!
//! ```python
//! import crosta, numpy as np
//! policy = crosta.Policy.load("runs/x/policy.safetensors", bf16=False, int8=False)
//! state = policy.new_state(4)
//! actions = policy.step(state, {"proprio": p, "extero": e})   # np.ndarray [4, A] float32
//! ```
//!
//! `obs` keys: `proprio` `[B, P]` float32, `extero` `[B, E]` float32 (when the spec has
//! E > 0), `rgb` a list of `[B, H, W, 3]` uint8 (one per camera of the spec),
//! `extero_present` `[B]` bool (default all true), `episode_start` `[B]` bool (default all
//! false). Any bad input raises ValueError naming the key and the expected shape.
//!
//! The shape rules ([`obs_input`]) build without Python, so the workspace tests cover them;
//! the bindings (`bindings.rs`) need the `python` feature, which maturin turns on.

pub mod denormals;
pub mod obs_input;

#[cfg(feature = "python")]
mod bindings;

/// The module's Rust allocations (tensors, caches, the actions handed to numpy, which Rust
/// also frees) reuse large freed blocks, as in the `crosta` binary: glibc would `mmap` and
/// unmap them every step (`crosta_core::block_cache`). Python's and numpy's own allocations
/// are untouched.
#[cfg(feature = "python")]
#[global_allocator]
static ALLOCATOR: crosta_core::block_cache::BlockCache = crosta_core::block_cache::BlockCache;
