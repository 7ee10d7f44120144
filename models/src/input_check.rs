//! Input checks of the policy interface: a [`SeqBatch`] or [`StepObs`] against the env spec
//! (every error names the field, what was expected and what was found), and the one-step
//! observation as a T = 1 batch.

use crate::error::{ModelError, Result};
use crate::observation::{SeqBatch, StepObs};
use crosta_core::{EnvSpec, Tensor, TensorU8};

fn input_err(field: &str, expected: impl Into<String>, found: impl Into<String>) -> ModelError {
    ModelError::PolicyInput {
        field: field.into(),
        expected: expected.into(),
        found: found.into(),
    }
}

/// Checks a [`SeqBatch`] against `spec`; returns (B, T).
pub(crate) fn check_seq(spec: &EnvSpec, b: &SeqBatch) -> Result<(usize, usize)> {
    let ps = b.proprio.shape();
    if ps.len() != 3 || ps[2] != spec.proprio_dim || ps[0] == 0 || ps[1] == 0 {
        return Err(input_err(
            "proprio",
            format!("[B,T,{}] with B, T ≥ 1", spec.proprio_dim),
            format!("{ps:?}"),
        ));
    }
    let (bb, t) = (ps[0], ps[1]);
    check_common(
        spec,
        &[bb, t],
        b.extero.as_ref(),
        &b.rgb,
        b.extero_present.len(),
    )?;
    Ok((bb, t))
}

/// Checks a [`StepObs`] against `spec` and `num_envs`.
pub(crate) fn check_step(spec: &EnvSpec, num_envs: usize, o: &StepObs) -> Result<()> {
    let ps = o.proprio.shape();
    if ps != [num_envs, spec.proprio_dim] {
        return Err(input_err(
            "proprio",
            format!("[{num_envs},{}]", spec.proprio_dim),
            format!("{ps:?}"),
        ));
    }
    check_common(
        spec,
        &[num_envs],
        o.extero.as_ref(),
        &o.rgb,
        o.extero_present.len(),
    )?;
    if o.episode_start.len() != num_envs {
        return Err(input_err(
            "episode_start",
            format!("{num_envs} flags"),
            format!("{}", o.episode_start.len()),
        ));
    }
    Ok(())
}

fn check_common(
    spec: &EnvSpec,
    lead: &[usize],
    extero: Option<&Tensor>,
    rgb: &[TensorU8],
    n_present: usize,
) -> Result<()> {
    let mut want = lead.to_vec();
    want.push(spec.extero_dim);
    match (spec.extero_dim, extero) {
        (0, None) => {}
        (0, Some(e)) => {
            return Err(input_err(
                "extero",
                "none (spec has extero_dim 0)",
                format!("{:?}", e.shape()),
            ))
        }
        (_, None) => return Err(input_err("extero", format!("{want:?}"), "none")),
        (_, Some(e)) if e.shape() != want.as_slice() => {
            return Err(input_err(
                "extero",
                format!("{want:?}"),
                format!("{:?}", e.shape()),
            ))
        }
        _ => {}
    }
    if rgb.len() != spec.cameras.len() {
        return Err(input_err(
            "rgb",
            format!("{} camera(s)", spec.cameras.len()),
            format!("{}", rgb.len()),
        ));
    }
    for (i, (img, cam)) in rgb.iter().zip(&spec.cameras).enumerate() {
        let mut w = lead.to_vec();
        w.extend_from_slice(&[cam.height, cam.width, 3]);
        if img.shape() != w.as_slice() {
            return Err(input_err(
                &format!("rgb[{i}] ('{}')", cam.name),
                format!("{w:?}"),
                format!("{:?}", img.shape()),
            ));
        }
    }
    let n: usize = lead.iter().product();
    if n_present != n {
        return Err(input_err(
            "extero_present",
            format!("{n} flags"),
            format!("{n_present}"),
        ));
    }
    Ok(())
}

/// A one-step observation as a `T = 1` sequence batch (same encoder path as training).
pub(crate) fn step_as_seq(o: &StepObs) -> SeqBatch {
    let b = o.proprio.dim(0);
    let add_t = |t: &Tensor| {
        let mut s = t.shape().to_vec();
        s.insert(1, 1);
        t.reshaped(&s)
    };
    SeqBatch {
        proprio: add_t(&o.proprio),
        extero: o.extero.as_ref().map(add_t),
        rgb: o
            .rgb
            .iter()
            .map(|im| {
                let mut s = im.shape().to_vec();
                s.insert(1, 1);
                im.reshaped(&s)
            })
            .collect(),
        extero_present: o.extero_present[..b].to_vec(),
    }
}
