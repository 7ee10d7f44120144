//! Policy checkpoints: one safetensors file with every parameter under its PyTorch
//! `state_dict` name and metadata `format`, `format_version`, `config` (JSON), `env_spec` (JSON).
//!
//! A policy with a [`Normalizer`] also stores its statistics as `normalizer.{proprio,extero,
//! action}.{mean,std}` (1-D f32); [`load_policy`] then returns a [`NormalizedPolicy`]. Files
//! without them (older checkpoints, runs with `normalize` off) load as the bare model.
//!
//! Loading checks everything: format and version, config (unknown arch, invalid sizes), spec,
//! missing/extra tensors and shapes (naming the tensor and both shapes), the normalizer's
//! lengths / finiteness / std > 0, corrupt files.

use crate::config::ModelConfig;
use crate::error::{pstr, ModelError, Result};
use crate::factory::build_policy;
use crate::limits::check_param_count;
use crate::normalize::{Normalizer, NORMALIZER_PREFIX};
use crate::normalized_policy::NormalizedPolicy;
use crate::policy::Policy;
use crosta_autograd::OPTIM_PREFIX;
use crosta_core::io::{SafeFile, SafeWriter};
use crosta_core::{EnvSpec, Tensor};
use std::collections::BTreeMap;
use std::path::Path;

/// Value of the `format` metadata key.
pub const POLICY_FORMAT: &str = "crosta-policy";
/// Value of the `format_version` metadata key.
pub const POLICY_FORMAT_VERSION: &str = "1";
/// Metadata keys the format reserves (extra metadata may not use them).
pub const RESERVED_KEYS: [&str; 4] = ["format", "format_version", "config", "env_spec"];

/// Writes `policy` to `path` atomically, with `extra_meta` (e.g. training step) added.
pub fn save_policy(
    path: impl AsRef<Path>,
    policy: &dyn Policy,
    extra_meta: &BTreeMap<String, String>,
) -> Result<()> {
    let path = path.as_ref();
    if let Some(k) = extra_meta
        .keys()
        .find(|k| RESERVED_KEYS.contains(&k.as_str()))
    {
        return Err(ModelError::InvalidArgument {
            name: "extra_meta".into(),
            detail: format!("key '{k}' is reserved by the checkpoint format"),
        });
    }
    if let Some(bad) = first_non_finite(policy) {
        return Err(ModelError::Checkpoint {
            path: pstr(path),
            detail: format!("not written: {bad}"),
        });
    }
    let spec = serde_json::to_string(policy.spec()).expect("EnvSpec serializes");
    let mut w = SafeWriter::new()
        .metadata(extra_meta)
        .meta("format", POLICY_FORMAT)
        .meta("format_version", POLICY_FORMAT_VERSION)
        .meta("config", policy.config().to_json())
        .meta("env_spec", spec);
    for (_, p) in policy.params().iter() {
        w = w.f32(p.name.clone(), &p.value);
    }
    let norm = normalizer_tensors(policy);
    for (name, t) in &norm {
        w = w.f32(name.clone(), t);
    }
    w.write_atomic(path)?;
    Ok(())
}

/// The first non-finite value among `tensors`, described ("tensor 'x' element 3 is NaN").
pub(crate) fn first_non_finite_in<'a>(
    tensors: impl IntoIterator<Item = (&'a str, &'a Tensor)>,
) -> Option<String> {
    tensors.into_iter().find_map(|(name, t)| {
        let i = t.data().iter().position(|x| !x.is_finite())?;
        Some(format!("tensor '{name}' element {i} is {}", t.data()[i]))
    })
}

/// The first non-finite parameter or normalizer value of `policy` (None: all finite).
pub(crate) fn first_non_finite(policy: &dyn Policy) -> Option<String> {
    let norm = normalizer_tensors(policy);
    let params = policy
        .params()
        .iter()
        .map(|(_, p)| (p.name.as_str(), &*p.value));
    first_non_finite_in(params.chain(norm.iter().map(|(n, t)| (n.as_str(), t))))
}

/// The `normalizer.*` tensors of `policy` (none without a normalizer).
pub(crate) fn normalizer_tensors(policy: &dyn Policy) -> Vec<(String, Tensor)> {
    policy
        .normalizer()
        .map(Normalizer::tensors)
        .unwrap_or_default()
}

/// The metadata of a checkpoint (format checked), its config and env spec.
pub fn read_policy_meta(
    file: &SafeFile,
) -> Result<(ModelConfig, EnvSpec, BTreeMap<String, String>)> {
    let path = pstr(file.path());
    let meta = file.metadata();
    let get = |k: &str| {
        meta.get(k).ok_or_else(|| ModelError::Checkpoint {
            path: path.clone(),
            detail: format!("metadata key '{k}' is missing (not a crosta policy checkpoint?)"),
        })
    };
    let fmt = get("format")?;
    if fmt != POLICY_FORMAT {
        return Err(ModelError::Checkpoint {
            path,
            detail: format!("format is '{fmt}', expected '{POLICY_FORMAT}'"),
        });
    }
    let ver = get("format_version")?;
    if ver != POLICY_FORMAT_VERSION {
        return Err(ModelError::Checkpoint {
            path,
            detail: format!(
                "format_version is '{ver}', this build reads '{POLICY_FORMAT_VERSION}'"
            ),
        });
    }
    let cfg = ModelConfig::from_json(get("config")?, &format!("{path}: metadata 'config'"))?;
    let spec: EnvSpec =
        crate::json_object::parse(get("env_spec")?).map_err(|e| ModelError::Checkpoint {
            path: path.clone(),
            detail: format!("metadata 'env_spec' is not a valid env spec: {e}"),
        })?;
    crate::factory::validate_spec(&spec).map_err(|e| ModelError::Checkpoint {
        path: path.clone(),
        detail: format!("metadata 'env_spec': {e}"),
    })?;
    Ok((cfg, spec, meta))
}

/// Compares, before any model is built, the parameter values `cfg` and `spec` imply
/// ([`param_count`](crate::limits::param_count), within [`crate::limits::MAX_PARAMS`]) with
/// the values the file's parameter tensors hold (all but the optimizer's and normalizer's).
/// Equal: `Ok(None)`. Different and the model would be more than twice the file (plus
/// 1M values): an error, nothing is built. Otherwise `Ok(Some(note))`: the model is small
/// enough to build, and the loader then names the missing, extra or misshaped tensor.
fn check_param_values(
    file: &SafeFile,
    cfg: &ModelConfig,
    spec: &EnvSpec,
) -> Result<Option<String>> {
    let path = pstr(file.path());
    let expected = check_param_count(cfg, spec).map_err(|detail| ModelError::Checkpoint {
        path: path.clone(),
        detail: format!("metadata 'config': {detail}"),
    })?;
    let mut found: u128 = 0;
    for name in file.names() {
        if name.starts_with(OPTIM_PREFIX) || name.starts_with(NORMALIZER_PREFIX) {
            continue;
        }
        found += file
            .shape(&name)?
            .iter()
            .map(|&s| s as u128)
            .product::<u128>();
    }
    if found == expected {
        return Ok(None);
    }
    let note = format!(
        "metadata 'config' ({} d_model {}, n_layers {}) and 'env_spec' imply {expected} parameter values, but the file's tensors hold {found}",
        cfg.arch.name(),
        cfg.d_model,
        cfg.n_layers
    );
    if expected > 2 * found + (1 << 20) {
        return Err(ModelError::Checkpoint { path, detail: note });
    }
    Ok(Some(note))
}

/// `msg` without a leading `"<path>: "`.
fn strip_path(msg: &str, path: &Path) -> String {
    let prefix = format!("{}: ", pstr(path));
    msg.strip_prefix(&prefix).unwrap_or(msg).to_string()
}

/// Loads a policy saved by [`save_policy`] (wrapped in its normalizer when it has one).
pub fn load_policy(path: impl AsRef<Path>) -> Result<Box<dyn Policy>> {
    let file = SafeFile::open(path.as_ref())?;
    let (cfg, spec, _) = read_policy_meta(&file)?;
    policy_from(&file, &cfg, &spec)
}

/// The policy stored in `file` whose metadata gave `cfg` and `spec`: model, parameters and
/// normalizer (other tensors under the optimizer's prefix are left to the caller).
pub(crate) fn policy_from(
    file: &SafeFile,
    cfg: &ModelConfig,
    spec: &EnvSpec,
) -> Result<Box<dyn Policy>> {
    let mismatch = check_param_values(file, cfg, spec)?;
    let mut policy = build_policy(cfg, spec, 0).map_err(|e| ModelError::Checkpoint {
        path: pstr(file.path()),
        detail: format!("cannot build the model it describes: {e}"),
    })?;
    let loaded = policy
        .params_mut()
        .load_from_allowing(file, &[NORMALIZER_PREFIX]);
    match (loaded, mismatch) {
        (Ok(()), None) => {}
        (Err(e), None) => return Err(e.into()),
        // The loader's message names the tensor; the note says what the config implies.
        (Err(e), Some(note)) => {
            return Err(ModelError::Checkpoint {
                path: pstr(file.path()),
                detail: format!("{} ({note})", strip_path(&e.to_string(), file.path())),
            })
        }
        (Ok(()), Some(note)) => {
            return Err(ModelError::Checkpoint {
                path: pstr(file.path()),
                detail: note,
            })
        }
    }
    Ok(match Normalizer::read(file, spec)? {
        Some(n) => Box::new(NormalizedPolicy::new(policy, n)?),
        None => policy,
    })
}
