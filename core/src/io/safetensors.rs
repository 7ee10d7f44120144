//! Safetensors files: an atomic writer for f32/u8 tensors plus string metadata
//! ([`SafeWriter`]) and a validating memory-mapped reader ([`SafeFile`]). Model parameters,
//! optimizer state, checkpoints and dataset shards are all such files.
//!
//! Files are plain safetensors (little-endian, C order), readable by `safetensors.torch`.
//! Every error names the file; tensor errors also name the tensor and what was expected/found.
//! Sizes are checked before anything is allocated (header length against the file length and
//! the format's limit; offsets against the data on open).

use super::error::FileError;
use crate::{Tensor, TensorU8};
use ::safetensors::tensor::Metadata;
use ::safetensors::{Dtype, SafeTensors};
use memmap2::Mmap;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

type Result<T, E = FileError> = std::result::Result<T, E>;

/// The JSON key safetensors reserves for the metadata map.
const METADATA_KEY: &str = "__metadata__";

/// Largest header the safetensors crate accepts (mirrors its private limit).
const MAX_HEADER: u64 = 100_000_000;

fn pstr(path: &Path) -> String {
    path.display().to_string()
}

fn io_err(path: &Path, cause: std::io::Error) -> FileError {
    FileError::Io {
        path: pstr(path),
        cause,
    }
}

fn corrupt(path: &Path, detail: impl Into<String>) -> FileError {
    FileError::Corrupt {
        path: pstr(path),
        detail: detail.into(),
    }
}

/// One tensor to write: f32 values or u8 bytes (images, flags).
#[derive(Clone, Copy, Debug)]
pub enum TensorEntry<'a> {
    /// Stored as `F32`.
    F32(&'a Tensor),
    /// Stored as `U8`.
    U8(&'a TensorU8),
}

impl TensorEntry<'_> {
    fn dtype(&self) -> &'static str {
        match self {
            TensorEntry::F32(_) => "F32",
            TensorEntry::U8(_) => "U8",
        }
    }
    fn shape(&self) -> &[usize] {
        match self {
            TensorEntry::F32(t) => t.shape(),
            TensorEntry::U8(t) => t.shape(),
        }
    }
    fn byte_len(&self) -> usize {
        match self {
            TensorEntry::F32(t) => t.numel() * 4,
            TensorEntry::U8(t) => t.numel(),
        }
    }
    fn write_to(&self, w: &mut impl Write) -> std::io::Result<()> {
        match self {
            TensorEntry::F32(t) => {
                if cfg!(target_endian = "little") {
                    w.write_all(bytemuck::cast_slice::<f32, u8>(t.data()))
                } else {
                    for chunk in t.data().chunks(4096) {
                        let bytes: Vec<u8> = chunk.iter().flat_map(|x| x.to_le_bytes()).collect();
                        w.write_all(&bytes)?;
                    }
                    Ok(())
                }
            }
            TensorEntry::U8(t) => w.write_all(t.data()),
        }
    }
}

/// Builder for one safetensors file: `SafeWriter::new().f32("w", &w).u8("rgb", &img)
/// .meta("config", json).write_atomic(path)`.
#[derive(Default)]
pub struct SafeWriter<'a> {
    entries: Vec<(String, TensorEntry<'a>)>,
    metadata: BTreeMap<String, String>,
}

impl<'a> SafeWriter<'a> {
    /// An empty writer.
    pub fn new() -> SafeWriter<'a> {
        SafeWriter::default()
    }

    /// Adds an f32 tensor.
    pub fn f32(mut self, name: impl Into<String>, t: &'a Tensor) -> Self {
        self.add(name, TensorEntry::F32(t));
        self
    }

    /// Adds a u8 tensor.
    pub fn u8(mut self, name: impl Into<String>, t: &'a TensorU8) -> Self {
        self.add(name, TensorEntry::U8(t));
        self
    }

    /// Adds one metadata entry (a later value for the same key replaces the earlier one).
    pub fn meta(mut self, key: impl Into<String>, value: impl Into<String>) -> Self {
        self.metadata.insert(key.into(), value.into());
        self
    }

    /// Adds every entry of `metadata`.
    pub fn metadata(mut self, metadata: &BTreeMap<String, String>) -> Self {
        self.extend_metadata(metadata);
        self
    }

    /// Adds a tensor in place (for loops); duplicates are reported by `write_atomic`.
    pub fn add(&mut self, name: impl Into<String>, entry: TensorEntry<'a>) -> &mut Self {
        self.entries.push((name.into(), entry));
        self
    }

    /// Adds metadata entries in place.
    pub fn extend_metadata(&mut self, metadata: &BTreeMap<String, String>) -> &mut Self {
        for (k, v) in metadata {
            self.metadata.insert(k.clone(), v.clone());
        }
        self
    }

    /// Number of tensors added so far.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when no tensor was added.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The safetensors header (length prefix excluded), padded to 8 bytes, and the data
    /// order. F32 tensors come first so every f32 payload is 4-byte aligned in the file.
    fn header(&self, path: &Path) -> Result<(Vec<u8>, Vec<usize>)> {
        let mut order: Vec<usize> = (0..self.entries.len()).collect();
        order.sort_by(|&a, &b| {
            let (na, ea) = &self.entries[a];
            let (nb, eb) = &self.entries[b];
            let rank = |e: &TensorEntry| matches!(e, TensorEntry::U8(_)) as u8;
            rank(ea).cmp(&rank(eb)).then(na.cmp(nb))
        });
        let mut map = serde_json::Map::new();
        if !self.metadata.is_empty() {
            let m: serde_json::Map<String, serde_json::Value> = self
                .metadata
                .iter()
                .map(|(k, v)| (k.clone(), serde_json::Value::String(v.clone())))
                .collect();
            map.insert(METADATA_KEY.to_string(), serde_json::Value::Object(m));
        }
        let mut offset = 0usize;
        for &i in &order {
            let (name, e) = &self.entries[i];
            if name == METADATA_KEY {
                return Err(FileError::InvalidName {
                    path: pstr(path),
                    name: name.clone(),
                    detail: "the name is reserved for the metadata map".into(),
                });
            }
            if map.contains_key(name) {
                return Err(FileError::DuplicateTensor {
                    path: pstr(path),
                    name: name.clone(),
                });
            }
            let end = offset + e.byte_len();
            map.insert(
                name.clone(),
                serde_json::json!({
                    "dtype": e.dtype(),
                    "shape": e.shape(),
                    "data_offsets": [offset, end],
                }),
            );
            offset = end;
        }
        let mut bytes = serde_json::to_vec(&serde_json::Value::Object(map))
            .map_err(|e| corrupt(path, format!("cannot encode header: {e}")))?;
        bytes.resize(bytes.len().next_multiple_of(8), b' ');
        if bytes.len() as u64 > MAX_HEADER {
            return Err(corrupt(
                path,
                format!(
                    "header of {} bytes exceeds the safetensors limit of {MAX_HEADER}",
                    bytes.len()
                ),
            ));
        }
        Ok((bytes, order))
    }

    /// Writes the file atomically ([`super::atomic_file`]).
    pub fn write_atomic(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let (header, order) = self.header(path)?;
        super::atomic_file::write_atomic_with(path, |w| {
            w.write_all(&(header.len() as u64).to_le_bytes())?;
            w.write_all(&header)?;
            for &i in &order {
                self.entries[i].1.write_to(w)?;
            }
            Ok(())
        })
        .map_err(|e| io_err(path, e))
    }
}

/// Writes f32 `tensors` and `metadata` to `path` atomically (see [`SafeWriter::write_atomic`]).
pub fn save_safetensors(
    path: impl AsRef<Path>,
    tensors: &[(&str, &Tensor)],
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    let mut w = SafeWriter::new().metadata(metadata);
    for (name, t) in tensors {
        w.add(*name, TensorEntry::F32(t));
    }
    w.write_atomic(path)
}

/// A validated, memory-mapped safetensors file. Tensors are copied out on request.
///
/// The header is fully checked on open (length, JSON, dtypes, offsets covering the data
/// exactly). As with any mmap, truncating the file while it is open is undefined (SIGBUS).
pub struct SafeFile {
    path: PathBuf,
    mmap: Mmap,
    data_start: usize,
    meta: Metadata,
}

impl std::fmt::Debug for SafeFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SafeFile")
            .field("path", &self.path)
            .field("tensors", &self.names().len())
            .finish()
    }
}

impl SafeFile {
    /// Opens and validates `path`; any malformation gives `FileError::Corrupt`.
    pub fn open(path: impl AsRef<Path>) -> Result<SafeFile> {
        let path = path.as_ref();
        let mut file = File::open(path).map_err(|e| io_err(path, e))?;
        let len = file.metadata().map_err(|e| io_err(path, e))?.len();
        if len < 8 {
            return Err(corrupt(
                path,
                format!("file is {len} bytes, shorter than the 8-byte header length"),
            ));
        }
        let mut prefix = [0u8; 8];
        file.read_exact(&mut prefix).map_err(|e| io_err(path, e))?;
        let n = u64::from_le_bytes(prefix);
        if n > len - 8 {
            return Err(corrupt(
                path,
                format!(
                    "header length {n} bytes runs past the end of the file ({len} bytes; \
                     truncated file?)"
                ),
            ));
        }
        if n > MAX_HEADER {
            return Err(corrupt(
                path,
                format!("header length {n} bytes exceeds the safetensors limit of {MAX_HEADER}"),
            ));
        }
        // SAFETY: the map is read-only; we never hand out references that outlive `self`.
        let mmap = unsafe { Mmap::map(&file) }.map_err(|e| io_err(path, e))?;
        let (n, meta) = SafeTensors::read_metadata(&mmap).map_err(|e| {
            let hint = match e {
                ::safetensors::SafeTensorError::MetadataIncompleteBuffer => {
                    " (the tensors' offsets do not end at the end of the file: truncated or \
                     padded file?)"
                }
                _ => "",
            };
            corrupt(path, format!("{e}{hint}"))
        })?;
        Ok(SafeFile {
            path: path.to_path_buf(),
            mmap,
            data_start: 8 + n,
            meta,
        })
    }

    /// The path the file was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// All tensor names, sorted.
    pub fn names(&self) -> Vec<String> {
        let mut names = self.meta.offset_keys();
        names.sort();
        names
    }

    /// True when tensor `name` is in the file.
    pub fn contains(&self, name: &str) -> bool {
        self.meta.info(name).is_some()
    }

    /// The string metadata (empty when the file has none).
    pub fn metadata(&self) -> BTreeMap<String, String> {
        self.meta
            .metadata()
            .as_ref()
            .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
            .unwrap_or_default()
    }

    fn info(&self, name: &str) -> Result<&::safetensors::tensor::TensorInfo> {
        self.meta
            .info(name)
            .ok_or_else(|| FileError::MissingTensor {
                path: pstr(&self.path),
                name: name.to_string(),
            })
    }

    /// The shape of tensor `name`.
    pub fn shape(&self, name: &str) -> Result<Vec<usize>> {
        Ok(self.info(name)?.shape.clone())
    }

    /// The dtype of tensor `name` as safetensors spells it (`F32`, `U8`, `BF16`, …).
    pub fn dtype(&self, name: &str) -> Result<String> {
        Ok(format!("{:?}", self.info(name)?.dtype))
    }

    /// The raw bytes of tensor `name` after checking its dtype is one of `accept`.
    fn bytes_of(&self, name: &str, expected: &str, accept: &[Dtype]) -> Result<(&[u8], &[usize])> {
        let info = self.info(name)?;
        if !accept.contains(&info.dtype) {
            return Err(FileError::DtypeMismatch {
                path: pstr(&self.path),
                name: name.to_string(),
                expected: expected.to_string(),
                found: format!("{:?}", info.dtype),
            });
        }
        let (s, e) = info.data_offsets;
        // Offsets were validated on open; keep a checked slice anyway (never panic on input).
        let bytes = self
            .mmap
            .get(self.data_start + s..self.data_start + e)
            .ok_or_else(|| {
                corrupt(
                    &self.path,
                    format!("tensor '{name}' data [{s}, {e}) lies outside the file"),
                )
            })?;
        Ok((bytes, &info.shape))
    }

    fn build<T: Copy + Default>(
        &self,
        name: &str,
        data: Vec<T>,
        shape: &[usize],
    ) -> Result<crate::TensorOf<T>> {
        crate::TensorOf::new(data, shape).map_err(|e| {
            corrupt(
                &self.path,
                format!("tensor '{name}' with shape {shape:?}: {e}"),
            )
        })
    }

    /// Tensor `name` as f32 (the file must store it as `F32`).
    pub fn f32(&self, name: &str) -> Result<Tensor> {
        let (bytes, shape) = self.bytes_of(name, "F32", &[Dtype::F32])?;
        let data: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        self.build(name, data, shape)
    }

    /// Tensor `name` as u8 (stored as `U8`, or `BOOL` as written by PyTorch for bool tensors).
    pub fn u8(&self, name: &str) -> Result<TensorU8> {
        let (bytes, shape) = self.bytes_of(name, "U8", &[Dtype::U8, Dtype::BOOL])?;
        self.build(name, bytes.to_vec(), shape)
    }

    /// The bytes of u8 tensor `name` without copying (borrowed from the map), and its shape.
    pub fn u8_view(&self, name: &str) -> Result<(&[u8], &[usize])> {
        self.bytes_of(name, "U8", &[Dtype::U8, Dtype::BOOL])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use FileError as E;

    fn tmp() -> tempfile::TempDir {
        tempfile::tempdir().expect("tempdir")
    }

    #[test]
    fn io_roundtrip_values_names_metadata() {
        let d = tmp();
        let p = d.path().join("m.safetensors");
        let a = Tensor::from_fn(&[2, 3], |i| i as f32 + 0.5);
        let e = Tensor::zeros(&[0, 4]);
        let img = TensorU8::from_fn(&[2, 2, 3], |i| (i * 20) as u8);
        SafeWriter::new()
            .f32("a", &a)
            .u8("rgb.front", &img)
            .f32("empty", &e)
            .meta("k", "v")
            .write_atomic(&p)
            .unwrap();
        let f = SafeFile::open(&p).unwrap();
        assert_eq!(f.names(), vec!["a", "empty", "rgb.front"]);
        assert_eq!(f.metadata().get("k").map(String::as_str), Some("v"));
        assert_eq!(f.f32("a").unwrap(), a);
        assert_eq!(f.f32("empty").unwrap().shape(), &[0, 4]);
        assert_eq!(f.u8("rgb.front").unwrap(), img);
        assert_eq!(f.u8_view("rgb.front").unwrap().0, img.data());
        assert_eq!(f.shape("rgb.front").unwrap(), vec![2, 2, 3]);
        assert_eq!(f.dtype("a").unwrap(), "F32");
        // the plain helper
        let r = d.path().join("plain.safetensors");
        save_safetensors(&r, &[("x", &a)], &BTreeMap::new()).unwrap();
        let f = SafeFile::open(&r).unwrap();
        assert!(f.metadata().is_empty());
        assert_eq!(f.f32("x").unwrap(), a);
    }

    #[test]
    fn io_dtype_mismatch_and_missing_tensor_errors() {
        let d = tmp();
        let img = TensorU8::full(&[3, 4], 7);
        let q = d.path().join("u8.safetensors");
        SafeWriter::new().u8("w", &img).write_atomic(&q).unwrap();
        let f = SafeFile::open(&q).unwrap();
        let msg = f.f32("w").unwrap_err().to_string();
        assert!(
            msg.contains("U8") && msg.contains("F32") && msg.contains("'w'"),
            "{msg}"
        );
        assert!(msg.contains("u8.safetensors"), "{msg}");
        assert!(matches!(f.f32("nope"), Err(E::MissingTensor { .. })));
    }

    #[test]
    fn io_writer_rejects_duplicates_and_reserved_names() {
        let d = tmp();
        let p = d.path().join("m.safetensors");
        let a = Tensor::zeros(&[1]);
        let err = SafeWriter::new()
            .f32("a", &a)
            .f32("a", &a)
            .write_atomic(&p)
            .unwrap_err();
        assert!(matches!(err, E::DuplicateTensor { .. }), "{err:?}");
        let err = SafeWriter::new()
            .f32("__metadata__", &a)
            .write_atomic(&p)
            .unwrap_err();
        assert!(matches!(err, E::InvalidName { .. }), "{err:?}");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 0);
    }

    fn valid_bytes(dir: &Path) -> Vec<u8> {
        let p = dir.join("ok.safetensors");
        let img = TensorU8::full(&[5], 1);
        SafeWriter::new()
            .f32("w", &Tensor::from_fn(&[4, 4], |i| i as f32))
            .f32("b", &Tensor::ones(&[4]))
            .u8("img", &img)
            .meta("k", "v")
            .write_atomic(&p)
            .unwrap();
        std::fs::read(&p).unwrap()
    }

    fn open_bytes(dir: &Path, name: &str, bytes: &[u8]) -> Result<SafeFile> {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        SafeFile::open(&p)
    }

    fn assert_corrupt(r: Result<SafeFile>, what: &str) {
        match r {
            Err(E::Corrupt { path, detail }) => {
                assert!(path.ends_with(".safetensors"), "{what}: path {path}");
                assert!(!detail.is_empty(), "{what}");
            }
            Err(e) => panic!("{what}: expected Corrupt, got {e}"),
            Ok(_) => panic!("{what}: corrupt file accepted"),
        }
    }

    #[test]
    fn io_truncated_files_are_errors() {
        let d = tmp();
        let bytes = valid_bytes(d.path());
        assert!(open_bytes(d.path(), "full.safetensors", &bytes).is_ok());
        for cut in 0..bytes.len() {
            assert_corrupt(
                open_bytes(d.path(), "cut.safetensors", &bytes[..cut]),
                &format!("cut at {cut}"),
            );
        }
        // trailing garbage is rejected too
        let mut longer = bytes.clone();
        longer.extend_from_slice(&[0; 3]);
        assert_corrupt(open_bytes(d.path(), "long.safetensors", &longer), "padded");
    }

    #[test]
    fn io_garbage_zero_length_huge_header() {
        let d = tmp();
        assert_corrupt(open_bytes(d.path(), "zero.safetensors", &[]), "zero-length");
        let garbage: Vec<u8> = (0..4096u32)
            .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
            .collect();
        assert_corrupt(
            open_bytes(d.path(), "garbage.safetensors", &garbage),
            "garbage",
        );
        let mut huge = u64::MAX.to_le_bytes().to_vec();
        huge.extend_from_slice(b"{}      ");
        assert_corrupt(
            open_bytes(d.path(), "huge.safetensors", &huge),
            "huge header",
        );
        let mut big = (200_000_000u64).to_le_bytes().to_vec();
        big.extend_from_slice(&[b' '; 64]);
        assert_corrupt(open_bytes(d.path(), "big.safetensors", &big), "big header");
        // valid length, bad JSON
        let mut bad = 8u64.to_le_bytes().to_vec();
        bad.extend_from_slice(b"{\"a\": [}");
        assert_corrupt(open_bytes(d.path(), "json.safetensors", &bad), "bad JSON");
        // offsets out of range / inconsistent with shape
        for header in [
            r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,800]}}"#,
            r#"{"a":{"dtype":"F32","shape":[3],"data_offsets":[0,8]}}"#,
            r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}}"#,
            r#"{"a":{"dtype":"F32","shape":[4611686018427387904,4],"data_offsets":[0,8]}}"#,
            r#"{"a":{"dtype":"Q7","shape":[2],"data_offsets":[0,8]}}"#,
            r#"{"a":{"dtype":"F32","shape":[1,1,1,1,1,1,1,2],"data_offsets":[0,8]}}"#,
        ] {
            let mut h = header.as_bytes().to_vec();
            h.resize(h.len().next_multiple_of(8), b' ');
            let mut b = (h.len() as u64).to_le_bytes().to_vec();
            b.extend_from_slice(&h);
            b.extend_from_slice(&[0u8; 8]);
            let r = open_bytes(d.path(), "off.safetensors", &b);
            match r {
                // rank 8 parses as a file, but reading the tensor must fail cleanly
                Ok(f) => {
                    let e = f.f32("a").unwrap_err();
                    assert!(matches!(e, E::Corrupt { .. }), "{header}: {e}");
                }
                Err(e) => assert!(matches!(e, E::Corrupt { .. }), "{header}: {e}"),
            }
        }
        // a missing file is an I/O error naming the path
        let e = SafeFile::open(d.path().join("absent.safetensors")).unwrap_err();
        assert!(
            matches!(&e, E::Io { path, .. } if path.contains("absent")),
            "{e}"
        );
    }

    #[test]
    fn io_atomic_write_leaves_no_temp_files() {
        let d = tmp();
        let p = d.path().join("ckpt.safetensors");
        let w = Tensor::from_fn(&[3, 4], |i| i as f32);
        for i in 0..3 {
            SafeWriter::new()
                .f32("w", &w)
                .meta("i", i.to_string())
                .write_atomic(&p)
                .unwrap();
        }
        let names: Vec<String> = std::fs::read_dir(d.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec!["ckpt.safetensors".to_string()]);
        assert_eq!(SafeFile::open(&p).unwrap().metadata()["i"], "2");
        // a failing write (directory missing) leaves nothing behind either
        let bad = d.path().join("no_such_dir").join("x.safetensors");
        let e = SafeWriter::new()
            .f32("w", &w)
            .write_atomic(&bad)
            .unwrap_err();
        assert!(e.to_string().contains("x.safetensors"), "{e}");
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
    }

    #[test]
    fn io_header_readable_by_safetensors_crate() {
        let d = tmp();
        let bytes = valid_bytes(d.path());
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let w = st.tensor("w").unwrap();
        assert_eq!(w.dtype(), Dtype::F32);
        assert_eq!(w.shape(), &[4, 4]);
        // header padded to 8, f32 payloads 4-byte aligned
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        assert_eq!(n % 8, 0);
    }
}
