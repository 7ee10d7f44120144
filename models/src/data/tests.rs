//! Dataset tests: write/read roundtrip over several shards, validation errors, resume after
//! a simulated crash, corrupt or missing shards, stats arithmetic, windows over a dataset.

use super::*;
use crate::error::ModelError;
use crosta_core::io::{FileError, SafeFile, SafeWriter, TensorEntry};
use crosta_core::{CameraSpec, EnvSpec, Tensor, TensorU8};
use std::collections::BTreeMap;
use std::path::Path;

fn spec(cameras: bool, extero: usize) -> EnvSpec {
    EnvSpec {
        task: "planar-peg".into(),
        backend: "embedded".into(),
        control_mode: "pd_joint_delta_pos".into(),
        proprio_dim: 4,
        extero_dim: extero,
        cameras: if cameras {
            vec![
                CameraSpec {
                    name: "front".into(),
                    height: 4,
                    width: 5,
                },
                CameraSpec {
                    name: "wrist".into(),
                    height: 3,
                    width: 2,
                },
            ]
        } else {
            vec![]
        },
        action_dim: 3,
        control_hz: 20.0,
        max_episode_steps: 100,
    }
}

/// A deterministic episode `i` of length `5 + i % 4` fitting `spec`.
#[allow(clippy::manual_is_multiple_of)] // `is_multiple_of` is newer than the MSRV (1.85)
fn episode(spec: &EnvSpec, i: usize) -> EpisodeRecord {
    let t = 5 + i % 4;
    let f = |k: usize| move |j: usize| (i * 1000 + k * 100 + j) as f32 * 0.01;
    let extero = (spec.extero_dim > 0).then(|| Tensor::from_fn(&[t, spec.extero_dim], f(1)));
    let rgb = spec
        .cameras
        .iter()
        .enumerate()
        .map(|(c, cam)| {
            let img = TensorU8::from_fn(&[t, cam.height, cam.width, 3], |j| (j * 7 + i + c) as u8);
            (cam.name.clone(), img)
        })
        .collect();
    let clean: Vec<u8> = (0..t).map(|j| (j != 1 && j != 2) as u8).collect();
    EpisodeRecord {
        proprio: Tensor::from_fn(&[t, spec.proprio_dim], f(0)),
        extero,
        rgb,
        action: Tensor::from_fn(&[t, spec.action_dim], f(2)),
        clean,
        meta: EpisodeMeta {
            seed: 1_000_000_007 + i as u64,
            success: i % 3 != 0,
            perturbations: vec![(1, 2)],
            expert_id: "scripted-v1".into(),
            had_recovery: i % 2 == 0,
        },
    }
}

fn write(dir: &Path, spec: &EnvSpec, n: usize, per_shard: usize) -> Manifest {
    let settings = serde_json::json!({"perturb_prob": 0.3, "expert": "scripted-v1"});
    let mut w = DatasetWriter::create(dir, spec, settings, per_shard).unwrap();
    for i in 0..n {
        w.append(episode(spec, i)).unwrap();
    }
    w.finish().unwrap()
}

fn names_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn data_roundtrip_two_cameras_extero_several_shards() {
    let d = tempfile::tempdir().unwrap();
    let s = spec(true, 3);
    let m = write(d.path(), &s, 7, 3);
    assert_eq!(m.shards.len(), 3);
    assert_eq!(
        m.shards.iter().map(|x| x.episode_count).collect::<Vec<_>>(),
        vec![3, 3, 1]
    );
    assert!(m.finished);
    assert_eq!(
        names_in(d.path()),
        vec![
            "manifest.json",
            "shard-00000.safetensors",
            "shard-00001.safetensors",
            "shard-00002.safetensors"
        ]
    );
    let ds = Dataset::open(d.path()).unwrap();
    assert_eq!(ds.len(), 7);
    assert_eq!(ds.spec(), &s);
    assert_eq!(ds.manifest().collection["perturb_prob"], 0.3);
    assert_eq!(ds.manifest().task, "planar-peg");
    let want_steps: usize = (0..7).map(|i| episode(&s, i).len()).sum();
    assert_eq!(ds.total_steps(), want_steps);
    for i in 0..7 {
        let want = episode(&s, i);
        let got = ds.episode(i).unwrap();
        assert_eq!(got, want, "episode {i}");
        assert_eq!(ds.episode_len(i).unwrap(), want.len());
        assert_eq!(ds.episode_meta(i).unwrap(), &want.meta);
        assert_eq!(ds.rgb_bytes(i, "wrist").unwrap(), want.rgb["wrist"].data());
        assert_eq!(ds.clean_flags(i).unwrap(), &want.clean[..]);
    }
    assert!(matches!(
        ds.episode(7),
        Err(ModelError::OutOfRange {
            index: 7,
            len: 7,
            ..
        })
    ));
    // tensor naming of the format
    let f = SafeFile::open(d.path().join("shard-00001.safetensors")).unwrap();
    assert!(f.contains("ep3.rgb.front") && f.contains("ep5.extero") && f.contains("ep4.clean"));
    assert_eq!(f.dtype("ep4.clean").unwrap(), "U8");
    assert!(f.metadata().contains_key("ep4.meta"));
    // compatibility
    ds.check_compatible(&s).unwrap();
    let mut other = s.clone();
    other.action_dim = 7;
    other.cameras.pop();
    match ds.check_compatible(&other) {
        Err(ModelError::SpecMismatch { differences, .. }) => {
            assert_eq!(differences.len(), 2, "{differences:?}");
            assert!(differences
                .iter()
                .any(|x| x.starts_with("action_dim: 3 vs 7")));
            assert!(differences.iter().any(|x| x.starts_with("cameras")));
        }
        r => panic!("expected SpecMismatch, got {r:?}"),
    }
    // windows over the dataset: one per step
    let idx = WindowIndex::new(&ds, DEFAULT_WINDOW_LEN).unwrap();
    assert_eq!(idx.len(), want_steps);
    assert_eq!(
        idx.get(5).unwrap(),
        WindowRef {
            ep: 1,
            start: 0,
            len: 1,
            pad: 15
        }
    );
    // a state-only dataset without cameras or extero works too
    let d2 = tempfile::tempdir().unwrap();
    let s2 = spec(false, 0);
    write(d2.path(), &s2, 2, 5);
    let ds2 = Dataset::open(d2.path()).unwrap();
    assert_eq!(ds2.episode(1).unwrap(), episode(&s2, 1));
}

fn expect_invalid(r: crate::Result<()>, field: &str, expected: &str, found: &str) {
    match r {
        Err(ModelError::InvalidEpisode {
            episode,
            field: f,
            expected: e,
            found: fo,
        }) => {
            assert_eq!(episode, 1);
            assert_eq!(f, field);
            assert!(
                e.contains(expected),
                "{field}: expected '{e}' to contain '{expected}'"
            );
            assert!(
                fo.contains(found),
                "{field}: found '{fo}' to contain '{found}'"
            );
        }
        r => panic!("{field}: expected InvalidEpisode, got {r:?}"),
    }
}

#[test]
fn data_append_validates_against_spec() {
    let d = tempfile::tempdir().unwrap();
    let s = spec(true, 3);
    let mut w = DatasetWriter::create(d.path(), &s, serde_json::json!({}), 10).unwrap();
    w.append(episode(&s, 0)).unwrap();
    let base = episode(&s, 1); // T = 6
    let mut e = base.clone();
    e.proprio = Tensor::zeros(&[6, 5]);
    expect_invalid(w.append(e), "proprio", "[6, 4]", "[6, 5]");
    let mut e = base.clone();
    e.proprio = Tensor::zeros(&[0, 4]);
    expect_invalid(w.append(e), "proprio", "T >= 1", "[0, 4]");
    let mut e = base.clone();
    e.extero = None;
    expect_invalid(w.append(e), "extero", "[6, 3]", "none");
    let mut e = base.clone();
    e.rgb.remove("front");
    expect_invalid(w.append(e), "rgb.front", "[6, 4, 5, 3]", "none");
    let mut e = base.clone();
    e.rgb
        .insert("front".into(), TensorU8::full(&[6, 5, 4, 3], 0));
    expect_invalid(w.append(e), "rgb.front", "[6, 4, 5, 3]", "[6, 5, 4, 3]");
    let mut e = base.clone();
    e.rgb
        .insert("side".into(), TensorU8::full(&[6, 4, 5, 3], 0));
    expect_invalid(w.append(e), "rgb.side", "front", "unknown camera 'side'");
    let mut e = base.clone();
    e.action = Tensor::zeros(&[5, 3]);
    expect_invalid(w.append(e), "action", "[6, 3]", "[5, 3]");
    let mut e = base.clone();
    e.action.data_mut()[7] = f32::NAN;
    expect_invalid(w.append(e), "action", "finite", "step 2, column 1");
    let mut e = base.clone();
    e.clean.pop();
    expect_invalid(w.append(e), "clean", "6 flags", "5 flags");
    let mut e = base.clone();
    e.clean[4] = 2;
    expect_invalid(w.append(e), "clean", "0 or 1", "2 at step 4");
    let mut e = base.clone();
    e.meta.perturbations.push((4, 3));
    expect_invalid(w.append(e), "meta.perturbations", "0..6", "(4, 3)");
    // rejected episodes do not advance the index; a valid one still goes in
    assert_eq!(w.next_episode(), 1);
    w.append(base.clone()).unwrap();
    let ds_manifest = w.finish().unwrap();
    assert_eq!(ds_manifest.episode_count, 2);
    // messages name the field, expected and found
    let mut e = base;
    e.proprio = Tensor::zeros(&[6, 5]);
    let msg = e.validate(&s, 9).unwrap_err().to_string();
    assert!(
        msg.contains("episode 9") && msg.contains("proprio") && msg.contains("[6, 4]"),
        "{msg}"
    );
    // a state-only spec rejects extero data it does not declare
    let s0 = spec(false, 0);
    let mut e = episode(&s0, 0);
    e.extero = Some(Tensor::zeros(&[5, 2]));
    let msg = e.validate(&s0, 0).unwrap_err().to_string();
    assert!(msg.contains("extero_dim 0"), "{msg}");
    // bad writer arguments / existing dataset
    let d2 = tempfile::tempdir().unwrap();
    assert!(matches!(
        DatasetWriter::create(d2.path(), &s, serde_json::json!(null), 0),
        Err(ModelError::InvalidArgument { .. })
    ));
    assert!(matches!(
        DatasetWriter::create(d.path(), &s, serde_json::json!(null), 3),
        Err(ModelError::AlreadyExists { .. })
    ));
}

#[test]
fn data_resume_after_simulated_crash() {
    let d = tempfile::tempdir().unwrap();
    let s = spec(true, 3);
    {
        let mut w = DatasetWriter::create(d.path(), &s, serde_json::json!({"n": 9}), 2).unwrap();
        for i in 0..5 {
            w.append(episode(&s, i)).unwrap();
        }
        assert_eq!(w.episodes_written(), 4);
        assert_eq!(w.next_episode(), 5);
        // crash: dropped with episode 4 buffered, shard 2 never written
    }
    // what a crash mid-write leaves behind: a partial temp shard and a temp manifest
    std::fs::write(
        d.path().join("shard-00002.safetensors.tmp-4242-0"),
        b"partial",
    )
    .unwrap();
    std::fs::write(d.path().join("manifest.json.tmp-4242-1"), b"{\"trunc").unwrap();
    std::fs::write(d.path().join("notes.txt"), b"user file").unwrap();
    // the interrupted dataset is valid and lists only the complete shards
    let ds = Dataset::open(d.path()).unwrap();
    assert_eq!(ds.len(), 4);
    assert!(!ds.manifest().finished);
    drop(ds);

    let mut w = DatasetWriter::resume(d.path()).unwrap();
    assert_eq!(w.next_episode(), 4);
    assert_eq!(
        names_in(d.path()),
        vec![
            "manifest.json",
            "notes.txt",
            "shard-00000.safetensors",
            "shard-00001.safetensors"
        ]
    );
    for i in 4..7 {
        w.append(episode(&s, i)).unwrap();
    }
    let m = w.finish().unwrap();
    assert_eq!(m.episode_count, 7);
    assert_eq!(m.collection["n"], 9);
    let ds = Dataset::open(d.path()).unwrap();
    assert_eq!(ds.len(), 7);
    for i in 0..7 {
        assert_eq!(ds.episode(i).unwrap(), episode(&s, i), "episode {i}");
    }
    drop(ds);

    // a shard written but not yet in the manifest (crash between the two renames)
    let manifest_before = std::fs::read(d.path().join(MANIFEST_FILE)).unwrap();
    let mut w = DatasetWriter::resume(d.path()).unwrap();
    assert_eq!(w.next_episode(), 7);
    w.append(episode(&s, 7)).unwrap();
    w.append(episode(&s, 8)).unwrap(); // writes shard-00004
    assert!(d.path().join("shard-00004.safetensors").exists());
    drop(w);
    std::fs::write(d.path().join(MANIFEST_FILE), &manifest_before).unwrap();
    let w = DatasetWriter::resume(d.path()).unwrap();
    assert!(!d.path().join("shard-00004.safetensors").exists());
    assert_eq!(w.next_episode(), 7);
    drop(w);

    // a listed shard that vanished is an error, not silently repaired
    std::fs::remove_file(d.path().join("shard-00001.safetensors")).unwrap();
    match DatasetWriter::resume(d.path()) {
        Err(ModelError::MissingShard { path, .. }) => {
            assert!(path.ends_with("shard-00001.safetensors"))
        }
        r => panic!("expected MissingShard, got {r:?}"),
    }
}

/// Rewrites shard `file` of `dir` with tensor `name` replaced by `f` (None = removed).
fn rewrite_shard(dir: &Path, file: &str, name: &str, repl: Option<TensorEntry<'_>>) {
    let path = dir.join(file);
    let src = SafeFile::open(&path).unwrap();
    let mut f32s = Vec::new();
    let mut u8s = Vec::new();
    for n in src.names() {
        if n == name {
            continue;
        }
        if src.dtype(&n).unwrap() == "F32" {
            f32s.push((n.clone(), src.f32(&n).unwrap()));
        } else {
            u8s.push((n.clone(), src.u8(&n).unwrap()));
        }
    }
    let meta = src.metadata();
    drop(src);
    let mut w = SafeWriter::new().metadata(&meta);
    for (n, t) in &f32s {
        w.add(n.clone(), TensorEntry::F32(t));
    }
    for (n, t) in &u8s {
        w.add(n.clone(), TensorEntry::U8(t));
    }
    if let Some(e) = repl {
        w.add(name, e);
    }
    w.write_atomic(&path).unwrap();
}

fn edit_manifest(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join(MANIFEST_FILE);
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
}

#[test]
fn data_corrupt_or_missing_shards_are_clear_errors() {
    let s = spec(true, 3);
    let fresh = || {
        let d = tempfile::tempdir().unwrap();
        write(d.path(), &s, 5, 2); // shards: eps 0-1, 2-3, 4
        d
    };
    let err = |d: &tempfile::TempDir| Dataset::open(d.path()).unwrap_err();

    // missing shard
    let d = fresh();
    std::fs::remove_file(d.path().join("shard-00002.safetensors")).unwrap();
    let e = err(&d);
    assert!(
        matches!(&e, ModelError::MissingShard { path, manifest }
        if path.ends_with("shard-00002.safetensors") && manifest.ends_with("manifest.json")),
        "{e}"
    );

    // truncated shard
    let d = fresh();
    let p = d.path().join("shard-00001.safetensors");
    let bytes = std::fs::read(&p).unwrap();
    std::fs::write(&p, &bytes[..bytes.len() - 10]).unwrap();
    let e = err(&d);
    assert!(
        matches!(&e, ModelError::File(FileError::Corrupt { path, .. }) if path.ends_with("shard-00001.safetensors")),
        "{e}"
    );

    // manifest episode count that disagrees with its shards
    let d = fresh();
    edit_manifest(d.path(), |v| v["episode_count"] = 6.into());
    let e = err(&d);
    assert!(matches!(&e, ModelError::Manifest { .. }), "{e}");
    assert!(
        e.to_string().contains("episode_count is 6") && e.to_string().contains("manifest.json"),
        "{e}"
    );

    // shard range that disagrees with the manifest
    let d = fresh();
    edit_manifest(d.path(), |v| {
        v["shards"][0]["episode_count"] = 1.into();
        v["shards"][1]["first_episode"] = 1.into();
        v["shards"][1]["episode_count"] = 3.into();
    });
    let e = err(&d);
    assert!(
        matches!(&e, ModelError::ShardMismatch { path, .. } if path.ends_with("shard-00000.safetensors")),
        "{e}"
    );
    assert!(e.to_string().contains("holds episodes 0..2"), "{e}");

    // step count that disagrees
    let d = fresh();
    edit_manifest(d.path(), |v| {
        let n = v["shards"][2]["step_count"].as_u64().unwrap();
        v["shards"][2]["step_count"] = (n + 1).into();
        let t = v["step_count"].as_u64().unwrap();
        v["step_count"] = (t + 1).into();
    });
    let e = err(&d);
    assert!(
        e.to_string().contains("shard-00002.safetensors") && e.to_string().contains("steps"),
        "{e}"
    );

    // unparseable manifest / wrong version
    let d = fresh();
    std::fs::write(d.path().join(MANIFEST_FILE), b"{ not json").unwrap();
    assert!(matches!(err(&d), ModelError::Manifest { .. }));
    let d = fresh();
    edit_manifest(d.path(), |v| v["format_version"] = 99.into());
    assert!(err(&d).to_string().contains("format_version 99"));
    let d = fresh();
    edit_manifest(d.path(), |v| v["task"] = "other".into());
    assert!(err(&d).to_string().contains("spec.task"));

    // tensor with the wrong shape
    let d = fresh();
    let bad = Tensor::zeros(&[6, 4]);
    rewrite_shard(
        d.path(),
        "shard-00000.safetensors",
        "ep1.action",
        Some(TensorEntry::F32(&bad)),
    );
    match err(&d) {
        ModelError::TensorShape {
            path,
            name,
            expected,
            found,
        } => {
            assert!(path.ends_with("shard-00000.safetensors"));
            assert_eq!(name, "ep1.action");
            assert_eq!(expected, vec![6, 3]);
            assert_eq!(found, vec![6, 4]);
        }
        e => panic!("expected TensorShape, got {e}"),
    }
    // tensor with the wrong dtype
    let d = fresh();
    let bad = Tensor::zeros(&[5]);
    rewrite_shard(
        d.path(),
        "shard-00000.safetensors",
        "ep0.clean",
        Some(TensorEntry::F32(&bad)),
    );
    let e = err(&d);
    assert!(
        matches!(&e, ModelError::TensorDtype { name, expected, found, .. }
        if name == "ep0.clean" && expected == "U8" && found == "F32"),
        "{e}"
    );
    // a missing camera tensor
    let d = fresh();
    rewrite_shard(d.path(), "shard-00001.safetensors", "ep3.rgb.wrist", None);
    let e = err(&d);
    assert!(
        matches!(&e, ModelError::MissingTensor { name, .. } if name == "ep3.rgb.wrist"),
        "{e}"
    );
    // an unexpected extra tensor
    let d = fresh();
    let extra = Tensor::zeros(&[2]);
    rewrite_shard(
        d.path(),
        "shard-00001.safetensors",
        "ep9.proprio",
        Some(TensorEntry::F32(&extra)),
    );
    assert!(err(&d)
        .to_string()
        .contains("unexpected tensor 'ep9.proprio'"));
    // clean flags outside 0/1
    let d = fresh();
    let flags = TensorU8::full(&[8], 3); // episode 3 has 8 steps
    rewrite_shard(
        d.path(),
        "shard-00001.safetensors",
        "ep3.clean",
        Some(TensorEntry::U8(&flags)),
    );
    let msg = err(&d).to_string();
    assert!(
        msg.contains("step 0 has flag 3") && msg.contains("ep3.clean"),
        "{msg}"
    );

    // a shard recorded with another spec (copied in from another dataset)
    let d = fresh();
    let other_dir = tempfile::tempdir().unwrap();
    let mut s2 = s.clone();
    s2.proprio_dim = 9;
    write(other_dir.path(), &s2, 2, 2);
    std::fs::copy(
        other_dir.path().join("shard-00000.safetensors"),
        d.path().join("shard-00000.safetensors"),
    )
    .unwrap();
    match err(&d) {
        ModelError::SpecMismatch {
            context,
            differences,
        } => {
            assert!(context.contains("shard-00000.safetensors"), "{context}");
            assert_eq!(differences, vec!["proprio_dim: 4 vs 9".to_string()]);
        }
        e => panic!("expected SpecMismatch, got {e}"),
    }
}

#[test]
fn data_stats_arithmetic() {
    let d = tempfile::tempdir().unwrap();
    let s = spec(false, 2);
    let mut w = DatasetWriter::create(d.path(), &s, serde_json::json!({}), 2).unwrap();
    // (length, success, perturbation windows, had_recovery)
    type Case = (usize, bool, Vec<(usize, usize)>, bool);
    let cases: [Case; 3] = [
        (10, true, vec![(2, 3)], false),
        (20, false, vec![(0, 5), (3, 4)], true), // overlapping: steps 0..7 = 7 steps
        (30, true, vec![], false),
    ];
    for (t, success, perturbations, had_recovery) in cases {
        w.append(EpisodeRecord {
            proprio: Tensor::zeros(&[t, 4]),
            extero: Some(Tensor::zeros(&[t, 2])),
            rgb: BTreeMap::new(),
            action: Tensor::zeros(&[t, 3]),
            clean: vec![1; t],
            meta: EpisodeMeta {
                seed: 1,
                success,
                perturbations,
                expert_id: "e".into(),
                had_recovery,
            },
        })
        .unwrap();
    }
    w.finish().unwrap();
    let ds = Dataset::open(d.path()).unwrap();
    let st = DatasetStats::of(&ds);
    assert_eq!(st.episodes, 3);
    assert_eq!(st.steps, 60);
    assert!((st.expert_success_rate - 2.0 / 3.0).abs() < 1e-12);
    assert!((st.perturbed_step_fraction - 10.0 / 60.0).abs() < 1e-12);
    assert!((st.recovery_episode_fraction - 1.0 / 3.0).abs() < 1e-12);
    assert!((st.mean_episode_len - 20.0).abs() < 1e-12);
    let json = st.to_json();
    let keys: Vec<&String> = json.as_object().unwrap().keys().collect();
    let mut want = vec![
        "episodes",
        "expert_success_rate",
        "mean_episode_len",
        "perturbed_step_fraction",
        "recovery_episode_fraction",
        "steps",
    ];
    want.sort();
    assert_eq!(keys, want);
    assert_eq!(serde_json::to_value(&st).unwrap(), json);
    assert_eq!(json["steps"], 60);
    let table = st.to_string();
    assert!(
        table.contains("mean_episode_len") && table.contains("20.00"),
        "{table}"
    );
    // an empty (interrupted before the first shard) dataset: zeros, no NaN
    let d = tempfile::tempdir().unwrap();
    drop(DatasetWriter::create(d.path(), &s, serde_json::json!({}), 2).unwrap());
    let st = DatasetStats::of(&Dataset::open(d.path()).unwrap());
    assert_eq!(st.episodes, 0);
    assert_eq!(st.perturbed_step_fraction, 0.0);
    assert_eq!(st.mean_episode_len, 0.0);
}
