//! The policy factory: [`build_policy`] makes the policy of a config's architecture, after
//! validating the config and the env spec.

use crate::config::{Arch, ModelConfig};
use crate::error::{ModelError, Result};
use crate::policy::Policy;
use crosta_core::EnvSpec;

/// Builds a policy of `cfg.arch` for `spec`, parameters initialized from `seed`.
pub fn build_policy(cfg: &ModelConfig, spec: &EnvSpec, seed: u64) -> Result<Box<dyn Policy>> {
    let cfg = cfg.clone().normalized();
    cfg.validate("model config")?;
    validate_spec(spec)?;
    crate::limits::check_param_count(&cfg, spec).map_err(|detail| ModelError::Config {
        context: "model config".into(),
        field: "(all sizes)".into(),
        detail,
    })?;
    Ok(match cfg.arch {
        Arch::Sta | Arch::Nohist | Arch::Xattn => Box::new(crate::transformer::DecoderPolicy::new(
            cfg,
            spec.clone(),
            seed,
        )?),
        Arch::Sa => Box::new(crate::sa::SaPolicy::new(cfg, spec.clone(), seed)?),
        Arch::Tcn | Arch::Lstm => Box::new(crate::temporal::TemporalPolicy::new(
            cfg,
            spec.clone(),
            seed,
        )?),
    })
}

/// Checks `spec` (dimensions ≥ 1 where required, sizes within [`crate::limits`]).
pub fn validate_spec(spec: &EnvSpec) -> Result<()> {
    let bad = |field: &str, detail: String| {
        Err(ModelError::Config {
            context: format!("env spec '{}'", spec.task),
            field: field.into(),
            detail,
        })
    };
    if spec.proprio_dim == 0 {
        return bad("proprio_dim", "must be ≥ 1, found 0".into());
    }
    if spec.action_dim == 0 {
        return bad("action_dim", "must be ≥ 1, found 0".into());
    }
    crate::limits::check_spec(spec).or_else(|(f, d)| bad(&f, d))
}
