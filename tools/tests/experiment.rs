//! `crosta experiment` end to end on tiny specs (embedded task, tiny model, a few training
//! steps): resume inside a cell (test hooks and a real SIGKILL) gives the results of an
//! uninterrupted run, a changed setting re-runs only the cells it affects, `--jobs 2` equals
//! `--jobs 1`, the report / results / figures are written, bad specs fail with one line.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_crosta");

/// A tiny spec: planar-recall, a 16-wide one-layer model, `steps` training steps.
fn spec(archs: &str, seeds: &str, steps: usize, extra_demo: &str, variants: &str) -> String {
    format!(
        r#"
name = "tiny"
tasks = ["planar-recall"]
archs = [{archs}]
train_seeds = [{seeds}]
[model]
preset = "small"
d_model = 16
n_layers = 1
n_heads = 2
history = 3
n_extero_tokens = 2
rnn_hidden = 16
[[demos]]
name = "a"
episodes = 6
{extra_demo}
[train]
steps = {steps}
batch = 4
window_len = 8
lr = 1e-3
warmup_fraction = 0.1
cosine = true
ckpt_every = 5
log_every = 5
[validation]
every = 10
episodes = 2
num_envs = 2
[eval]
episodes = 3
variants = [{variants}]
num_envs = 2
max_steps = 40
[report]
figures = ["main"]
"#
    )
}

fn write_spec(dir: &Path, text: &str) -> PathBuf {
    let p = dir.join("spec.toml");
    std::fs::write(&p, text).unwrap();
    p
}

fn crosta(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .expect("the crosta binary runs")
}

fn run_ok(args: &[&str]) -> String {
    let o = crosta(args);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(o.status.success(), "crosta {args:?} failed:\n{err}");
    err
}

fn run_exp(spec: &Path, out: &Path, extra: &[&str]) -> String {
    let mut args = vec![
        "experiment",
        "run",
        spec.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run_ok(&args)
}

/// results.json without what legitimately differs between runs (times, thread counts, machine).
fn numbers(out: &Path) -> Value {
    let text = std::fs::read_to_string(out.join("results.json")).unwrap();
    let mut v: Value = serde_json::from_str(&text).unwrap();
    let mut cells = v["cells"].take();
    for c in cells.as_array_mut().unwrap() {
        let t = &mut c["train"];
        t["train_seconds"] = Value::Null;
        t["threads"] = Value::Null;
        for (_, e) in c["evals"].as_object_mut().unwrap() {
            e["threads"] = Value::Null;
            if let Some(r) = e["result"].as_object_mut() {
                for k in ["policy_us_per_step", "env_us_per_step", "wall_seconds"] {
                    r.remove(k);
                }
            }
        }
    }
    serde_json::json!({ "cells": cells, "groups": v["groups"].take() })
}

fn cell_dir(out: &Path, demo: &str, arch: &str, seed: u64) -> PathBuf {
    out.join(format!("cells/planar-recall/{demo}/base/{arch}-s{seed}"))
}

fn bytes(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn text(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// True when two files hold the same bytes (compared without printing them).
fn same_bytes(a: &Path, b: &Path) -> bool {
    bytes(a) == bytes(b)
}

/// The parameters of a policy checkpoint, by name.
fn params(p: &Path) -> Vec<(String, Vec<f32>)> {
    let policy = crosta_models::load_policy(p).unwrap();
    policy
        .params()
        .iter()
        .map(|(_, q)| (q.name.clone(), q.value.data().to_vec()))
        .collect()
}

#[test]
fn resume_inside_a_cell_equals_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let s = write_spec(
        tmp.path(),
        &spec("\"sta\"", "0", 20, "", "\"full\", \"masked\""),
    );
    let straight = tmp.path().join("straight");
    run_exp(&s, &straight, &[]);

    let resumed = tmp.path().join("resumed");
    // Stopped inside training (step 7: between checkpoints 5 and 10, after validation 1 of 2).
    let err = run_exp(&s, &resumed, &["--stop-after-steps", "7"]);
    assert!(err.contains("stopped at step 7"), "{err}");
    let o = crosta(&[
        "experiment",
        "status",
        s.to_str().unwrap(),
        "--out",
        resumed.to_str().unwrap(),
    ]);
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("partial: step 7/20"), "{table}");
    let report = std::fs::read_to_string(resumed.join("report.md")).unwrap();
    assert!(
        report.contains("PARTIAL") && report.contains("planar-recall/a/base/sta/s0"),
        "{report}"
    );
    // Then stopped after the first of the two evaluations.
    let err = run_exp(&s, &resumed, &["--stop-after-evals", "1"]);
    assert!(err.contains("resuming training at step 7"), "{err}");
    let evals = cell_dir(&resumed, "a", "sta", 0).join("eval");
    assert_eq!(std::fs::read_dir(&evals).unwrap().count(), 1);
    let kept = text(&evals.join("full.json"));
    // The last session only runs the missing evaluation.
    let err = run_exp(&s, &resumed, &[]);
    assert!(
        !err.contains("resuming training") && err.contains("masked success"),
        "{err}"
    );
    assert!(
        !err.contains("full success"),
        "the finished variant is not re-run: {err}"
    );
    assert_eq!(text(&evals.join("full.json")), kept);

    assert_eq!(numbers(&resumed), numbers(&straight));
    let (r, s0) = (
        cell_dir(&resumed, "a", "sta", 0),
        cell_dir(&straight, "a", "sta", 0),
    );
    assert!(same_bytes(
        &r.join("run/best.safetensors"),
        &s0.join("run/best.safetensors")
    ));
    // last.safetensors also stores wall time: compare its parameters.
    assert!(params(&r.join("run/last.safetensors")) == params(&s0.join("run/last.safetensors")));
    // Running a finished experiment again changes nothing.
    let err = run_exp(&s, &resumed, &[]);
    assert!(err.contains("0 to run"), "{err}");
    assert_eq!(numbers(&resumed), numbers(&straight));
}

#[test]
fn a_killed_run_resumes_to_the_same_results() {
    let tmp = tempfile::tempdir().unwrap();
    let text =
        spec("\"nohist\"", "0", 1500, "", "\"full\"").replace("ckpt_every = 5", "ckpt_every = 50");
    let s = write_spec(tmp.path(), &text);
    let straight = tmp.path().join("straight");
    run_exp(&s, &straight, &[]);

    let killed = tmp.path().join("killed");
    let cell = cell_dir(&killed, "a", "nohist", 0);
    let mut child = Command::new(BIN)
        .args([
            "experiment",
            "run",
            s.to_str().unwrap(),
            "--out",
            killed.to_str().unwrap(),
        ])
        .env("RAYON_NUM_THREADS", "2")
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    // Kill (SIGKILL) once a checkpoint exists and training has not finished.
    let mut killed_mid_training = false;
    while t0.elapsed() < Duration::from_secs(120) {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if cell.join("run/last.safetensors").exists() && !cell.join("train.json").exists() {
            child.kill().unwrap();
            killed_mid_training = !cell.join("train.json").exists();
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.wait().unwrap();
    let err = run_exp(&s, &killed, &[]);
    if killed_mid_training {
        assert!(err.contains("resuming training at step"), "{err}");
    } else {
        eprintln!("note: the run finished training before it could be killed");
    }
    assert_eq!(numbers(&killed), numbers(&straight));
}

#[test]
fn a_changed_setting_reruns_only_the_cells_it_affects() {
    let tmp = tempfile::tempdir().unwrap();
    let b = "[[demos]]\nname = \"b\"\nepisodes = 6\nseed = 100";
    let s = write_spec(tmp.path(), &spec("\"nohist\"", "0", 10, b, "\"full\""));
    let out = tmp.path().join("out");
    run_exp(&s, &out, &[]);
    let train_a = text(&cell_dir(&out, "a", "nohist", 0).join("train.json"));
    let eval_a = text(&cell_dir(&out, "a", "nohist", 0).join("eval/full.json"));

    // Demo b gets more episodes: only its cell re-runs (its data is extended).
    let b2 = b.replace("episodes = 6", "episodes = 8");
    let s = write_spec(tmp.path(), &spec("\"nohist\"", "0", 10, &b2, "\"full\""));
    let err = run_exp(&s, &out, &[]);
    assert!(
        err.contains("planar-recall/b/base/nohist/s0: settings changed (demo.episodes)"),
        "{err}"
    );
    assert!(
        !err.contains("planar-recall/a/base/nohist/s0: settings changed"),
        "{err}"
    );
    assert_eq!(
        text(&cell_dir(&out, "a", "nohist", 0).join("train.json")),
        train_a
    );
    let r: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let b_cell = r["cells"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["demo"] == "b")
        .unwrap();
    assert_eq!(b_cell["train"]["dataset"]["episodes"], 8);

    // A new eval variant: evaluations only, no cell is trained again.
    let s = write_spec(
        tmp.path(),
        &spec("\"nohist\"", "0", 10, &b2, "\"full\", \"masked\""),
    );
    let err = run_exp(&s, &out, &[]);
    assert!(
        !err.contains("settings changed") && !err.contains("trained "),
        "{err}"
    );
    assert_eq!(err.matches("masked success").count(), 2, "{err}");
    assert_eq!(
        text(&cell_dir(&out, "a", "nohist", 0).join("train.json")),
        train_a
    );
    assert_eq!(
        text(&cell_dir(&out, "a", "nohist", 0).join("eval/full.json")),
        eval_a
    );
}

#[test]
fn two_jobs_give_the_results_of_one() {
    let tmp = tempfile::tempdir().unwrap();
    let s = write_spec(
        tmp.path(),
        &spec("\"sta\", \"xattn\"", "0, 1", 15, "", "\"full\""),
    );
    let one = tmp.path().join("one");
    let two = tmp.path().join("two");
    run_exp(&s, &one, &["--jobs", "1"]);
    let err = run_exp(&s, &two, &["--jobs", "2"]);
    assert!(err.contains("2 job(s) × 1 thread(s)"), "{err}");
    assert_eq!(numbers(&one), numbers(&two));
    for (arch, seed) in [("sta", 0), ("xattn", 1)] {
        assert!(
            same_bytes(
                &cell_dir(&one, "a", arch, seed).join("run/best.safetensors"),
                &cell_dir(&two, "a", arch, seed).join("run/best.safetensors"),
            ),
            "{arch} s{seed}"
        );
    }
}

#[test]
fn report_results_and_figures_of_a_tiny_spec() {
    let tmp = tempfile::tempdir().unwrap();
    let s = write_spec(
        tmp.path(),
        &spec(
            "\"sta\", \"nohist\"",
            "0, 1",
            10,
            "",
            "\"full\", \"history=2\"",
        ),
    );
    let out = tmp.path().join("out");
    // Partial first: one cell of four.
    run_exp(&s, &out, &["--max-cells", "1"]);
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(
        report.contains("(PARTIAL)") && report.contains("3 of 4 cells are not done"),
        "{report}"
    );
    run_exp(&s, &out, &["--only-archs", "nohist"]);
    let r: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(
        (r["cells_done"].as_u64(), r["cells_total"].as_u64()),
        (Some(3), Some(4))
    );
    run_exp(&s, &out, &[]);

    let r: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(r["complete"], true);
    assert_eq!(r["cells"].as_array().unwrap().len(), 4);
    assert!(r["machine"]["cpu_model"]
        .as_str()
        .is_some_and(|s| !s.is_empty()));
    assert!(r["machine"]["git_commit"].as_str().is_some());
    assert_eq!(r["sessions"].as_array().unwrap().len(), 3);
    assert!(r["total_wall_seconds"].as_f64().unwrap() > 0.0);
    // Every cell has both variants; nohist (k = 0) skips history=2, sta (k = 3) runs it.
    for c in r["cells"].as_array().unwrap() {
        let h = &c["evals"]["history=2"];
        if c["arch"] == "nohist" {
            assert!(h["skipped"]
                .as_str()
                .unwrap()
                .contains("exceeds the trained history"));
        } else {
            assert_eq!(h["result"]["history"], 2);
            assert_eq!(h["result"]["episodes"], 3);
        }
        let full = &c["evals"]["full"]["result"];
        let rate = full["success_rate"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&rate));
        assert_eq!(
            full["successes"].as_u64().unwrap() as f64,
            (rate * 3.0).round()
        );
    }
    // Groups: two seeds → t interval around the mean of the per-seed values.
    let g = r["groups"]
        .as_array()
        .unwrap()
        .iter()
        .find(|g| g["arch"] == "sta" && g["eval_variant"] == "full")
        .unwrap();
    let per_seed: Vec<f64> = g["summary"]["per_seed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(per_seed.len(), 2);
    let mean = (per_seed[0] + per_seed[1]) / 2.0;
    assert!((g["summary"]["mean"].as_f64().unwrap() - mean).abs() < 1e-12);
    assert_eq!(g["summary"]["method"], "t");
    assert!(
        g["summary"]["low"].as_f64().unwrap() <= mean
            && mean <= g["summary"]["high"].as_f64().unwrap()
    );

    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(!report.contains("PARTIAL"), "{report}");
    for needle in [
        "| arch | mean ± std | 95% interval | per seed | seeds | STA vs |",
        "| sta |",
        "| nohist |",
        "eval `history=2`",
        "skipped",
        "![main.png](main.png)",
    ] {
        assert!(
            report.contains(needle),
            "report lacks '{needle}':\n{report}"
        );
    }
    assert!(
        report.contains("within noise")
            || report.contains("STA higher")
            || report.contains("STA lower"),
        "{report}"
    );
    // The figure decodes as a PNG of the chart size.
    let decoder = png::Decoder::new(std::io::BufReader::new(
        std::fs::File::open(out.join("main.png")).unwrap(),
    ));
    let reader = decoder.read_info().unwrap();
    assert_eq!((reader.info().width, reader.info().height), (960, 600));

    // `report` rewrites the same numbers; `status` lists every cell as done.
    let before = numbers(&out);
    std::fs::remove_file(out.join("report.md")).unwrap();
    run_ok(&[
        "experiment",
        "report",
        s.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(out.join("report.md").exists());
    assert_eq!(numbers(&out), before);
    let o = crosta(&[
        "experiment",
        "status",
        s.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let table = String::from_utf8_lossy(&o.stdout);
    assert_eq!(table.matches(" done ").count(), 4, "{table}");
    assert!(table.contains("4 done, 0 partial, 0 pending"), "{table}");
}

#[test]
fn bad_specs_and_flags_fail_with_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let s = write_spec(
        tmp.path(),
        &spec("\"sta\", \"gpt\"", "0", 10, "", "\"full\""),
    );
    let o = crosta(&[
        "experiment",
        "run",
        s.to_str().unwrap(),
        "--out",
        tmp.path().join("o").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("spec.toml") && err.contains("archs[1]") && err.contains("gpt"),
        "{err}"
    );

    let s = write_spec(tmp.path(), &spec("\"sta\"", "0", 10, "", "\"full\""));
    let o = crosta(&[
        "experiment",
        "run",
        s.to_str().unwrap(),
        "--only-archs",
        "lstm",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--only-archs") && err.contains("lstm"),
        "{err}"
    );

    let o = crosta(&[
        "experiment",
        "run",
        s.to_str().unwrap(),
        "--only-tasks",
        "planar-pег",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("--only-tasks") && err.contains("planar-pег") && err.contains("planar-recall"),
        "{err}"
    );

    let o = crosta(&[
        "experiment",
        "status",
        tmp.path().join("none.toml").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("none.toml"));
}

#[test]
fn only_tasks_runs_and_collects_only_those_tasks() {
    let tmp = tempfile::tempdir().unwrap();
    let text = spec("\"nohist\"", "0", 10, "", "\"full\"").replace(
        "tasks = [\"planar-recall\"]",
        "tasks = [\"planar-recall\", \"planar-peg\"]",
    );
    let s = write_spec(tmp.path(), &text);
    let out = tmp.path().join("out");
    run_exp(&s, &out, &["--only-tasks", "planar-peg"]);
    let r: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    assert_eq!(
        (r["cells_done"].as_u64(), r["cells_total"].as_u64()),
        (Some(1), Some(2))
    );
    let data: Vec<String> = std::fs::read_dir(out.join("data"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(data, vec!["planar-peg".to_string()], "{data:?}");
}

#[test]
fn a_cell_with_equal_settings_is_copied_from_another_experiment() {
    let tmp = tempfile::tempdir().unwrap();
    let a_dir = tmp.path().join("a");
    std::fs::create_dir_all(&a_dir).unwrap();
    let a = write_spec(&a_dir, &spec("\"nohist\"", "0", 10, "", "\"full\""));
    let out_a = tmp.path().join("out-a");
    run_exp(&a, &out_a, &[]);

    // Another study: other names for the demo setting, one more eval variant, the same
    // training; it names out-a (a sibling of its output) in [run] reuse.
    let b_dir = tmp.path().join("b");
    std::fs::create_dir_all(&b_dir).unwrap();
    let b_text = spec("\"nohist\"", "0", 10, "", "\"full\", \"masked\"")
        .replace("name = \"tiny\"", "name = \"tiny-b\"")
        .replace("name = \"a\"", "name = \"b\"")
        + "[run]\nreuse = [\"out-a\"]\n";
    let b = write_spec(&b_dir, &b_text);
    let out_b = tmp.path().join("out-b");
    let o = crosta(&[
        "experiment",
        "run",
        b.to_str().unwrap(),
        "--out",
        out_b.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("data planar-recall/b: copied from"), "{err}");
    assert!(err.contains("trained cell copied from"), "{err}");
    let (cell_a, cell_b) = (
        cell_dir(&out_a, "a", "nohist", 0),
        cell_dir(&out_b, "b", "nohist", 0),
    );
    assert!(cell_b.join("reused.json").is_file());
    assert!(same_bytes(
        &cell_a.join("run/best.safetensors"),
        &cell_b.join("run/best.safetensors")
    ));
    let result = |p: &Path| -> Value {
        serde_json::from_str::<Value>(&text(p)).unwrap()["result"]["success_rate"].clone()
    };
    assert_eq!(
        result(&cell_a.join("eval/full.json")),
        result(&cell_b.join("eval/full.json"))
    );
    assert!(cell_b.join("eval/masked.json").is_file());

    // A training setting that differs is not copied: it trains.
    let c = write_spec(&b_dir, &b_text.replace("steps = 10", "steps = 11"));
    let o = crosta(&[
        "experiment",
        "run",
        c.to_str().unwrap(),
        "--out",
        out_b.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(!err.contains("trained cell copied from"), "{err}");
    assert!(!cell_b.join("reused.json").exists());
}

#[test]
fn done_cells_are_restored_from_a_committed_results_file() {
    let tmp = tempfile::tempdir().unwrap();
    let spec_text = spec("\"nohist\"", "0, 1", 10, "", "\"full\"");
    let sp = write_spec(tmp.path(), &spec_text);
    let out_a = tmp.path().join("out-a");
    run_exp(&sp, &out_a, &[]);
    let committed = tmp.path().join("results.json");
    std::fs::copy(out_a.join("results.json"), &committed).unwrap();
    // Each session records its CPU, and the report names the CPUs of every session.
    let report_a = text(&out_a.join("report.md"));
    assert!(
        report_a.contains("in 1 session(s); report written on"),
        "{report_a}"
    );

    // A new machine: only the results file is left. Restored, the report is the same and
    // `run` has nothing to train.
    let out_b = tmp.path().join("out-b");
    let restore = |spec: &Path, out: &Path, from: &Path| {
        crosta(&[
            "experiment",
            "restore",
            spec.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--from",
            from.to_str().unwrap(),
        ])
    };
    let o = restore(&sp, &out_b, &committed);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("2 cells restored"), "{err}");
    run_ok(&[
        "experiment",
        "report",
        sp.to_str().unwrap(),
        "--out",
        out_b.to_str().unwrap(),
    ]);
    assert_eq!(numbers(&out_a), numbers(&out_b));
    run_exp(&sp, &out_b, &[]);
    assert!(!cell_dir(&out_b, "a", "nohist", 0).join("run").exists());
    assert_eq!(numbers(&out_a), numbers(&out_b));
    let sessions = |o: &Path| -> usize {
        serde_json::from_str::<Value>(&text(&o.join("sessions.json")))
            .unwrap()
            .as_array()
            .unwrap()
            .len()
    };
    assert_eq!(sessions(&out_b), sessions(&out_a) + 1);

    // A restored cell has no checkpoint: a new evaluation variant is a clear error.
    let sub = |name: &str| {
        let d = tmp.path().join(name);
        std::fs::create_dir_all(&d).unwrap();
        d
    };
    let more = write_spec(
        &sub("more"),
        &spec_text.replace("\"full\"]", "\"full\", \"masked\"]"),
    );
    let o = crosta(&[
        "experiment",
        "run",
        more.to_str().unwrap(),
        "--out",
        out_b.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && err.contains("restored from a results file"),
        "{err}"
    );

    // Changed settings are refused, whether the file carries each cell's settings or (as
    // files written before restore existed) only the resolved spec.
    let mut legacy: Value = serde_json::from_str(&text(&committed)).unwrap();
    for c in legacy["cells"].as_array_mut().unwrap() {
        c.as_object_mut().unwrap().remove("settings");
    }
    for x in legacy["sessions"].as_array_mut().unwrap() {
        x.as_object_mut().unwrap().remove("cpu");
    }
    let legacy_file = tmp.path().join("legacy.json");
    std::fs::write(&legacy_file, legacy.to_string()).unwrap();
    let longer = write_spec(
        &sub("longer"),
        &spec_text.replace("steps = 10", "steps = 11"),
    );
    // A dataset collected again that differs (another machine) shows as two rows.
    let mut other: Value = serde_json::from_str(&text(&committed)).unwrap();
    other["cells"][1]["train"]["dataset"]["steps"] = serde_json::json!(1);
    let other_file = tmp.path().join("other.json");
    std::fs::write(&other_file, other.to_string()).unwrap();
    let out_d = tmp.path().join("out-d");
    let o = restore(&sp, &out_d, &other_file);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    run_ok(&[
        "experiment",
        "report",
        sp.to_str().unwrap(),
        "--out",
        out_d.to_str().unwrap(),
    ]);
    let report = text(&out_d.join("report.md"));
    assert!(report.contains("collected more than once"), "{report}");
    assert!(report.contains("(cells nohist/s1)"), "{report}");
    let report_a = text(&out_a.join("report.md"));
    assert!(!report_a.contains("collected more than once"), "{report_a}");

    for from in [&committed, &legacy_file] {
        let out_c = tmp.path().join(format!(
            "out-c-{}",
            from.file_stem().unwrap().to_string_lossy()
        ));
        let o = restore(&longer, &out_c, from);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{err}");
        assert!(
            err.contains("0 cells restored") && err.contains("train.steps"),
            "{err}"
        );
        let o = restore(&sp, &out_c, from);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("2 cells restored"), "{err}");
    }
    let out_legacy = tmp.path().join("out-c-legacy");
    run_ok(&[
        "experiment",
        "report",
        sp.to_str().unwrap(),
        "--out",
        out_legacy.to_str().unwrap(),
    ]);
    let report = text(&out_legacy.join("report.md"));
    assert!(
        report.contains("CPU not recorded in 1 session(s)"),
        "{report}"
    );
}
