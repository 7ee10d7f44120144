//! A model's parameters as one safetensors file ([`crosta_core::io`]): `ParamStore::save`
//! and the strict `ParamStore::load` (every parameter present with its shape, no unknown
//! tensors except optimizer state under [`OPTIM_PREFIX`]).

use crate::error::{AutogradError, Result};
use crate::params::{ParamId, ParamStore};
use crosta_core::io::{SafeFile, SafeWriter, TensorEntry};
use crosta_core::Tensor;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// Tensor names with this prefix hold optimizer state; `ParamStore::load` ignores them.
pub const OPTIM_PREFIX: &str = "optim.";

impl ParamStore {
    /// Writes every parameter (by name) and `metadata` to `path` atomically.
    pub fn save(&self, path: impl AsRef<Path>, metadata: &BTreeMap<String, String>) -> Result<()> {
        let mut w = SafeWriter::new().metadata(metadata);
        for (_, p) in self.iter() {
            w.add(p.name.clone(), TensorEntry::F32(&p.value));
        }
        Ok(w.write_atomic(path)?)
    }

    /// Loads every parameter from `path` (strict: all present, same shapes, no unknown tensors
    /// except names starting with [`OPTIM_PREFIX`]); returns the file's metadata.
    /// Nothing changes unless the whole file fits. Gradient accumulators are cleared.
    pub fn load(&mut self, path: impl AsRef<Path>) -> Result<BTreeMap<String, String>> {
        let file = SafeFile::open(path)?;
        self.load_from(&file)?;
        Ok(file.metadata())
    }

    /// Like [`ParamStore::load`] from an already opened file.
    pub fn load_from(&mut self, file: &SafeFile) -> Result<()> {
        self.load_from_allowing(file, &[])
    }

    /// Like [`ParamStore::load_from`], also accepting tensors whose names start with one of
    /// `other_prefixes` (data that the caller reads itself, e.g. `normalizer.` statistics).
    pub fn load_from_allowing(&mut self, file: &SafeFile, other_prefixes: &[&str]) -> Result<()> {
        let values = self.read_params_allowing(file, other_prefixes)?;
        self.apply_params(values);
        Ok(())
    }

    /// Validates `file` against this store and reads every parameter, changing nothing.
    pub(crate) fn read_params(&self, file: &SafeFile) -> Result<Vec<(ParamId, Tensor)>> {
        self.read_params_allowing(file, &[])
    }

    /// [`ParamStore::read_params`], tolerating extra tensors under `other_prefixes`.
    fn read_params_allowing(
        &self,
        file: &SafeFile,
        other_prefixes: &[&str],
    ) -> Result<Vec<(ParamId, Tensor)>> {
        let path = file.path().display().to_string();
        let mut values = Vec::with_capacity(self.len());
        for (id, p) in self.iter() {
            if !file.contains(&p.name) {
                return Err(AutogradError::MissingTensor {
                    path,
                    name: p.name.clone(),
                });
            }
            let shape = file.shape(&p.name)?;
            if shape != p.value.shape() {
                return Err(AutogradError::ShapeMismatch {
                    path,
                    name: p.name.clone(),
                    expected: p.value.shape().to_vec(),
                    found: shape,
                });
            }
            values.push((id, file.f32(&p.name)?));
        }
        for name in file.names() {
            let allowed = name.starts_with(OPTIM_PREFIX)
                || other_prefixes.iter().any(|p| name.starts_with(p));
            if self.id(&name).is_none() && !allowed {
                return Err(AutogradError::UnexpectedTensor { path, name });
            }
        }
        Ok(values)
    }

    /// Installs values read by `read_params` and clears gradients.
    pub(crate) fn apply_params(&mut self, values: Vec<(ParamId, Tensor)>) {
        for (id, t) in values {
            let p = self.get_mut(id);
            p.value = Arc::new(t);
            p.grad = None;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::AutogradError as E;

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().expect("tempdir")
    }

    fn sample_store() -> ParamStore {
        let mut s = ParamStore::new();
        s.add(
            "blocks.0.q.weight",
            Tensor::from_fn(&[3, 4], |i| i as f32 * 0.25 - 1.0),
        );
        s.add("blocks.0.q.bias", Tensor::from_fn(&[3], |i| -(i as f32)));
        s.add("scale", Tensor::scalar(3.5));
        s
    }

    fn meta() -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("config".to_string(), "{\"width\": 128}".to_string());
        m.insert("format".to_string(), "1".to_string());
        m
    }

    #[test]
    fn params_roundtrip_values_names_metadata() {
        let d = tmp();
        let store = sample_store();
        let q = d.path().join("params.safetensors");
        store.save(&q, &meta()).unwrap();
        let mut fresh = ParamStore::new();
        fresh.add("blocks.0.q.weight", Tensor::zeros(&[3, 4]));
        fresh.add("blocks.0.q.bias", Tensor::zeros(&[3]));
        fresh.add("scale", Tensor::zeros(&[]));
        let id = fresh.id("scale").unwrap();
        fresh.accumulate_one(id, &Tensor::scalar(1.0));
        let m = fresh.load(&q).unwrap();
        assert_eq!(m, meta());
        for ((_, a), (_, b)) in store.iter().zip(fresh.iter()) {
            assert_eq!(a.name, b.name);
            assert_eq!(*a.value, *b.value);
            assert!(b.grad.is_none());
        }
        // a failing save names the file
        let bad = d.path().join("no_such_dir").join("x.safetensors");
        let e = store.save(&bad, &BTreeMap::new()).unwrap_err();
        assert!(e.to_string().contains("x.safetensors"), "{e}");
    }

    #[test]
    fn params_missing_extra_shape_errors() {
        let d = tmp();
        let p = d.path().join("m.safetensors");
        sample_store().save(&p, &BTreeMap::new()).unwrap();

        // missing: the model has a parameter the file lacks
        let mut s = sample_store();
        s.add("extra.param", Tensor::zeros(&[2]));
        match s.load(&p) {
            Err(E::MissingTensor { name, path }) => {
                assert_eq!(name, "extra.param");
                assert!(path.contains("m.safetensors"));
            }
            r => panic!("expected MissingTensor, got {r:?}"),
        }
        // extra: the file has a tensor the model lacks
        let mut s = ParamStore::new();
        s.add("blocks.0.q.weight", Tensor::zeros(&[3, 4]));
        s.add("blocks.0.q.bias", Tensor::zeros(&[3]));
        let err = s.load(&p).unwrap_err();
        assert!(
            matches!(&err, E::UnexpectedTensor { name, .. } if name == "scale"),
            "{err:?}"
        );
        // nothing was changed by the failed load
        assert_eq!(s.value(ParamId(0)), &Tensor::zeros(&[3, 4]));
        // shape mismatch names both shapes
        let mut s = sample_store();
        *s.get_mut(ParamId(0)) = crate::Param {
            name: "blocks.0.q.weight".into(),
            value: Arc::new(Tensor::zeros(&[4, 3])),
            grad: None,
        };
        let msg = s.load(&p).unwrap_err().to_string();
        assert!(msg.contains("blocks.0.q.weight"), "{msg}");
        assert!(msg.contains("[3, 4]") && msg.contains("[4, 3]"), "{msg}");
        assert!(msg.contains("m.safetensors"), "{msg}");
        // optimizer-state tensors are tolerated by load
        let q = d.path().join("with_optim.safetensors");
        let z = Tensor::zeros(&[3]);
        let store = sample_store();
        let mut w = SafeWriter::new().f32("optim.exp_avg.scale", &z);
        for (_, prm) in store.iter() {
            w.add(prm.name.clone(), TensorEntry::F32(&prm.value));
        }
        w.write_atomic(&q).unwrap();
        sample_store().load(&q).unwrap();
    }
}
