//! The observation dict of `Policy.step` without Python: which keys, dtypes and shapes a
//! policy's spec expects for B envs ([`ObsLayout`]), and the assembly of a [`StepObs`] from
//! arrays already read out of numpy ([`ObsArrays`]), with one-line errors that name the key,
//! the expected shape and what was found. The pyo3 layer (`bindings.rs`) only reads arrays and
//! checks dtypes; every shape / presence rule lives here and is tested in the workspace build.

use crosta_core::{EnvSpec, Tensor, TensorU8};
use crosta_models::StepObs;

/// The keys `Policy.step` reads, in the order the docs list them.
pub const KEYS: [&str; 5] = [
    "proprio",
    "extero",
    "rgb",
    "extero_present",
    "episode_start",
];

/// Element type of one input array.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    /// `numpy.float32` (other real dtypes are converted once).
    F32,
    /// `numpy.uint8` (images; never converted).
    U8,
    /// `numpy.bool_` (flags; never converted).
    Bool,
}

impl Dtype {
    /// numpy's name of the dtype.
    pub fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "float32",
            Dtype::U8 => "uint8",
            Dtype::Bool => "bool",
        }
    }
}

/// What one key (or one camera of `rgb`) must hold.
#[derive(Clone, Debug, PartialEq)]
pub struct Expected {
    /// How the key is written in messages: `obs["proprio"]`, `obs["rgb"][1] (camera "hand")`.
    pub key: String,
    /// Element type.
    pub dtype: Dtype,
    /// Symbolic shape, e.g. `[B, P]`.
    pub dims: &'static str,
    /// The shape for this policy and batch.
    pub shape: Vec<usize>,
}

impl Expected {
    /// `obs["proprio"]: expected a float32 array of shape [B, P] = [4, 9]`.
    pub fn describe(&self) -> String {
        format!(
            "{}: expected a {} array of shape {} = {:?}",
            self.key,
            self.dtype.name(),
            self.dims,
            self.shape
        )
    }

    /// [`Expected::describe`] followed by `, got {found}`.
    pub fn mismatch(&self, found: &str) -> String {
        format!("{}, got {found}", self.describe())
    }

    /// The message for a missing required key.
    pub fn missing(&self) -> String {
        format!(
            "{} is missing: expected a {} array of shape {} = {:?}",
            self.key,
            self.dtype.name(),
            self.dims,
            self.shape
        )
    }
}

/// Every input a policy with `spec` expects for `num_envs` envs.
#[derive(Clone, Debug)]
pub struct ObsLayout {
    /// `proprio` `[B, P]`.
    pub proprio: Expected,
    /// `extero` `[B, E]` (None when the spec has `extero_dim` 0).
    pub extero: Option<Expected>,
    /// One `[B, H, W, 3]` image per camera of the spec, in spec order.
    pub rgb: Vec<Expected>,
    /// The cameras' names, in spec order.
    pub cameras: Vec<String>,
    /// `extero_present` `[B]` (optional, default all true).
    pub extero_present: Expected,
    /// `episode_start` `[B]` (optional, default all false).
    pub episode_start: Expected,
}

impl ObsLayout {
    /// The layout for `spec` at batch `num_envs`.
    pub fn new(spec: &EnvSpec, num_envs: usize) -> ObsLayout {
        let b = num_envs;
        let key = |k: &str| format!("obs[\"{k}\"]");
        ObsLayout {
            proprio: Expected {
                key: key("proprio"),
                dtype: Dtype::F32,
                dims: "[B, P]",
                shape: vec![b, spec.proprio_dim],
            },
            extero: (spec.extero_dim > 0).then(|| Expected {
                key: key("extero"),
                dtype: Dtype::F32,
                dims: "[B, E]",
                shape: vec![b, spec.extero_dim],
            }),
            rgb: spec
                .cameras
                .iter()
                .enumerate()
                .map(|(i, c)| Expected {
                    key: format!("obs[\"rgb\"][{i}] (camera \"{}\")", c.name),
                    dtype: Dtype::U8,
                    dims: "[B, H, W, 3]",
                    shape: vec![b, c.height, c.width, 3],
                })
                .collect(),
            cameras: spec
                .cameras
                .iter()
                .map(|c| format!("{:?}", c.name))
                .collect(),
            extero_present: Expected {
                key: key("extero_present"),
                dtype: Dtype::Bool,
                dims: "[B]",
                shape: vec![b],
            },
            episode_start: Expected {
                key: key("episode_start"),
                dtype: Dtype::Bool,
                dims: "[B]",
                shape: vec![b],
            },
        }
    }

    /// The message for an `rgb` list of the wrong length (or not a list).
    pub fn rgb_count(&self, found: &str) -> String {
        format!(
            "obs[\"rgb\"]: expected a list of {} uint8 arrays of shape [B, H, W, 3] (cameras {}), got {found}",
            self.rgb.len(),
            if self.cameras.is_empty() {
                "none".to_string()
            } else {
                self.cameras.join(", ")
            }
        )
    }
}

/// The message for a key `Policy.step` does not read.
pub fn unknown_key(key: &str) -> String {
    format!(
        "obs has unknown key {key:?} (expected keys: {})",
        KEYS.join(", ")
    )
}

/// One array read out of numpy: shape and C-order elements.
#[derive(Clone, Debug, PartialEq)]
pub struct Array<T> {
    /// Shape.
    pub shape: Vec<usize>,
    /// Elements, row-major.
    pub data: Vec<T>,
}

/// The arrays found in the dict (None: key absent).
#[derive(Clone, Debug, Default)]
pub struct ObsArrays {
    /// `proprio`.
    pub proprio: Option<Array<f32>>,
    /// `extero`.
    pub extero: Option<Array<f32>>,
    /// `rgb`, one per list element.
    pub rgb: Option<Vec<Array<u8>>>,
    /// `extero_present`.
    pub extero_present: Option<Array<bool>>,
    /// `episode_start`.
    pub episode_start: Option<Array<bool>>,
}

fn checked<T>(exp: &Expected, a: Array<T>) -> Result<Array<T>, String> {
    if a.shape != exp.shape {
        return Err(exp.mismatch(&format!("shape {:?}", a.shape)));
    }
    Ok(a)
}

fn flags(exp: &Expected, a: Option<Array<bool>>, default: bool) -> Result<Vec<bool>, String> {
    match a {
        Some(a) => Ok(checked(exp, a)?.data),
        None => Ok(vec![default; exp.shape[0]]),
    }
}

/// The [`StepObs`] for `layout` from `arrays`: required keys present, every shape as the layout
/// says; `extero_present` defaults to all true, `episode_start` to all false (a fresh state
/// starts every env's episode anyway).
pub fn assemble(layout: &ObsLayout, arrays: ObsArrays) -> Result<StepObs, String> {
    let proprio = arrays
        .proprio
        .ok_or_else(|| layout.proprio.missing())
        .and_then(|a| checked(&layout.proprio, a))?;
    let extero = match (&layout.extero, arrays.extero) {
        (Some(exp), Some(a)) => Some(checked(exp, a)?),
        (Some(exp), None) => return Err(exp.missing()),
        (None, Some(a)) => {
            return Err(format!(
                "obs[\"extero\"]: this policy's spec has no exteroceptive input (extero_dim 0), got shape {:?}; leave the key out",
                a.shape
            ))
        }
        (None, None) => None,
    };
    let rgb = match arrays.rgb {
        None if layout.rgb.is_empty() => Vec::new(),
        None => return Err(layout.rgb_count("no \"rgb\" key")),
        Some(v) if v.len() != layout.rgb.len() => {
            return Err(layout.rgb_count(&format!("{} arrays", v.len())))
        }
        Some(v) => v
            .into_iter()
            .zip(&layout.rgb)
            .map(|(a, exp)| checked(exp, a))
            .collect::<Result<Vec<_>, String>>()?,
    };
    Ok(StepObs {
        proprio: Tensor::from_vec(proprio.data, &proprio.shape),
        extero: extero.map(|a| Tensor::from_vec(a.data, &a.shape)),
        rgb: rgb
            .into_iter()
            .map(|a| TensorU8::from_vec(a.data, &a.shape))
            .collect(),
        extero_present: flags(&layout.extero_present, arrays.extero_present, true)?,
        episode_start: flags(&layout.episode_start, arrays.episode_start, false)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crosta_core::CameraSpec;

    fn spec(extero: usize, cams: usize) -> EnvSpec {
        EnvSpec {
            extero_dim: extero,
            cameras: (0..cams)
                .map(|i| CameraSpec {
                    name: format!("cam{i}"),
                    height: 4,
                    width: 5,
                })
                .collect(),
            ..EnvSpec::paper_state("t")
        }
    }

    fn f32s(shape: &[usize]) -> Array<f32> {
        let n = shape.iter().product::<usize>();
        Array {
            shape: shape.to_vec(),
            data: (0..n).map(|i| i as f32 * 0.5).collect(),
        }
    }

    fn u8s(shape: &[usize]) -> Array<u8> {
        let n = shape.iter().product::<usize>();
        Array {
            shape: shape.to_vec(),
            data: (0..n).map(|i| (i % 251) as u8).collect(),
        }
    }

    fn full(b: usize) -> ObsArrays {
        ObsArrays {
            proprio: Some(f32s(&[b, 9])),
            extero: Some(f32s(&[b, 30])),
            rgb: Some(vec![u8s(&[b, 4, 5, 3])]),
            extero_present: Some(Array {
                shape: vec![b],
                data: vec![false; b],
            }),
            episode_start: Some(Array {
                shape: vec![b],
                data: vec![true; b],
            }),
        }
    }

    #[test]
    fn assembles_the_arrays_unchanged() {
        let layout = ObsLayout::new(&spec(30, 1), 3);
        let a = full(3);
        let o = assemble(&layout, a.clone()).unwrap();
        assert_eq!(o.proprio.shape(), &[3, 9]);
        assert_eq!(o.proprio.data(), &a.proprio.unwrap().data[..]);
        assert_eq!(o.extero.unwrap().data(), &a.extero.unwrap().data[..]);
        assert_eq!(o.rgb.len(), 1);
        assert_eq!(o.rgb[0].shape(), &[3, 4, 5, 3]);
        assert_eq!(o.rgb[0].data(), &a.rgb.unwrap()[0].data[..]);
        assert_eq!(o.extero_present, vec![false; 3]);
        assert_eq!(o.episode_start, vec![true; 3]);
    }

    #[test]
    fn optional_flags_default_to_present_and_continuing() {
        let layout = ObsLayout::new(&spec(30, 0), 2);
        let a = ObsArrays {
            proprio: Some(f32s(&[2, 9])),
            extero: Some(f32s(&[2, 30])),
            ..ObsArrays::default()
        };
        let o = assemble(&layout, a).unwrap();
        assert_eq!(o.extero_present, vec![true, true]);
        assert_eq!(o.episode_start, vec![false, false]);
        assert!(o.rgb.is_empty());
    }

    #[test]
    fn every_bad_input_names_the_key_and_the_expected_shape() {
        let layout = ObsLayout::new(&spec(30, 1), 3);
        let err = |f: &dyn Fn(&mut ObsArrays)| {
            let mut a = full(3);
            f(&mut a);
            assemble(&layout, a).unwrap_err()
        };
        assert_eq!(
            err(&|a| a.proprio = Some(f32s(&[3, 8]))),
            "obs[\"proprio\"]: expected a float32 array of shape [B, P] = [3, 9], got shape [3, 8]"
        );
        assert_eq!(
            err(&|a| a.proprio = None),
            "obs[\"proprio\"] is missing: expected a float32 array of shape [B, P] = [3, 9]"
        );
        // Wrong batch.
        assert_eq!(
            err(&|a| a.extero = Some(f32s(&[2, 30]))),
            "obs[\"extero\"]: expected a float32 array of shape [B, E] = [3, 30], got shape [2, 30]"
        );
        assert!(err(&|a| a.extero = None).starts_with("obs[\"extero\"] is missing"));
        assert_eq!(
            err(&|a| a.rgb = Some(vec![u8s(&[3, 5, 4, 3])])),
            "obs[\"rgb\"][0] (camera \"cam0\"): expected a uint8 array of shape [B, H, W, 3] = [3, 4, 5, 3], got shape [3, 5, 4, 3]"
        );
        assert_eq!(
            err(&|a| a.rgb = Some(vec![])),
            "obs[\"rgb\"]: expected a list of 1 uint8 arrays of shape [B, H, W, 3] (cameras \"cam0\"), got 0 arrays"
        );
        assert!(err(&|a| a.rgb = None).contains("got no \"rgb\" key"));
        assert_eq!(
            err(&|a| a.episode_start = Some(Array {
                shape: vec![4],
                data: vec![true; 4]
            })),
            "obs[\"episode_start\"]: expected a bool array of shape [B] = [3], got shape [4]"
        );
        assert!(err(&|a| a.extero_present = Some(Array {
            shape: vec![3, 1],
            data: vec![true; 3]
        }))
        .starts_with("obs[\"extero_present\"]: expected a bool array of shape [B] = [3]"));
    }

    #[test]
    fn extero_for_a_spec_without_it_is_an_error() {
        let layout = ObsLayout::new(&spec(0, 0), 1);
        let a = ObsArrays {
            proprio: Some(f32s(&[1, 9])),
            extero: Some(f32s(&[1, 30])),
            ..ObsArrays::default()
        };
        let e = assemble(&layout, a).unwrap_err();
        assert!(e.starts_with("obs[\"extero\"]: this policy's spec has no exteroceptive input"));
    }

    #[test]
    fn unknown_keys_list_the_accepted_ones() {
        assert_eq!(
            unknown_key("extro"),
            "obs has unknown key \"extro\" (expected keys: proprio, extero, rgb, extero_present, episode_start)"
        );
    }
}
