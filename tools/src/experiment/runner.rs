//! `crosta experiment run`: collect the datasets the pending cells need, run the cells on J
//! jobs (each with its own rayon pool of threads / J threads, entered with
//! `ThreadPoolBuilder::install`), show one progress line, and rewrite the report after every
//! finished cell and at the end. Finished cells are skipped; interrupted ones continue.
//!
//! Results do not depend on J: a cell's randomness is a function of its seeds, its
//! data-parallel chunk count is fixed by the spec (not the thread count), and every cell runs
//! inside a pool, where crosta's kernels run sequentially (`crosta_core::threads::in_worker`)
//! whatever the pool's size, so the same operations run in the same order.

use super::cell_run::{run_cell, Event, Outcome, Reporter, StopRules};
use super::data::ensure_dataset;
use super::machine::git_commit;
use super::progress::ExperimentProgress;
use super::results::{record_session, Results, Session};
use super::reuse;
use super::spec::{Spec, MANISKILL_PREFIX};
use super::state::cell_state;
use super::write_report;
use anyhow::{anyhow, bail, Context, Result};
use crosta_models::config::Arch;
use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// Options of one `experiment run` invocation.
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    /// Output directory.
    pub out: PathBuf,
    /// Concurrent cells (default: the spec's `[run] jobs`).
    pub jobs: Option<usize>,
    /// Run only the cells of these architectures (the report still covers every cell).
    pub only_archs: Option<Vec<String>>,
    /// Run only the cells of these tasks (only their datasets are collected).
    pub only_tasks: Option<Vec<String>>,
    /// Output directories of other experiments to copy finished cells and datasets from
    /// (besides the spec's `[run] reuse`).
    pub reuse: Vec<PathBuf>,
    /// Run at most this many cells in this invocation.
    pub max_cells: Option<usize>,
    /// Test hooks that stop inside a cell.
    pub stop: StopRules,
}

/// The cells `opts` selects, as indices into `spec.cells`.
fn selected_cells(spec: &Spec, opts: &RunOptions) -> Result<Vec<usize>> {
    let archs: Option<Vec<Arch>> = match &opts.only_archs {
        None => None,
        Some(list) => Some(
            list.iter()
                .map(|a| {
                    let arch = Arch::parse(a).map_err(|e| anyhow!("--only-archs: {e}"))?;
                    if !spec.archs.contains(&arch) {
                        bail!(
                            "--only-archs: '{a}' is not one of the spec's archs ({})",
                            spec.archs
                                .iter()
                                .map(|a| a.name())
                                .collect::<Vec<_>>()
                                .join(", ")
                        );
                    }
                    Ok(arch)
                })
                .collect::<Result<_>>()?,
        ),
    };
    if let Some(tasks) = &opts.only_tasks {
        if let Some(t) = tasks.iter().find(|t| !spec.tasks.contains(t)) {
            bail!(
                "--only-tasks: '{t}' is not one of the spec's tasks ({})",
                spec.tasks.join(", ")
            );
        }
    }
    Ok((0..spec.cells.len())
        .filter(|&i| {
            let c = &spec.cells[i];
            archs.as_ref().is_none_or(|a| a.contains(&c.arch))
                && opts.only_tasks.as_ref().is_none_or(|t| t.contains(&c.task))
        })
        .collect())
}

fn panic_text(p: Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<String>()
        .cloned()
        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
        .unwrap_or_else(|| "(no message)".into())
}

/// Runs the experiment (see the module doc); returns the results as last written.
pub fn run_experiment(spec: &Spec, opts: &RunOptions) -> Result<Results> {
    if !cfg!(feature = "maniskill") {
        if let Some(t) = spec.tasks.iter().find(|t| t.starts_with(MANISKILL_PREFIX)) {
            bail!(
                "{}: tasks: '{t}' needs a crosta built with --features maniskill",
                spec.origin
            );
        }
    }
    let out = &opts.out;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let t0 = Instant::now();
    let selected = selected_cells(spec, opts)?;
    let mut fractions = BTreeMap::new();
    let mut todo = VecDeque::new();
    for &i in &selected {
        let st = cell_state(spec, out, &spec.cells[i]);
        fractions.insert(i, st.fraction());
        if !st.is_done() {
            todo.push_back(i);
        }
    }
    if let Some(n) = opts.max_cells {
        todo.truncate(n);
    }
    let mut progress = ExperimentProgress::new(fractions);
    let threads = spec
        .run
        .threads
        .unwrap_or_else(rayon::current_num_threads)
        .max(1);
    let jobs = opts.jobs.unwrap_or(spec.run.jobs).max(1);
    let jobs = jobs.min(todo.len().max(1));
    let per_job = (threads / jobs).max(1);
    let since_epoch = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default();
    let mut session = Session {
        id: format!("{}-{}", since_epoch.as_millis(), std::process::id()),
        started_unix: since_epoch.as_secs(),
        wall_seconds: 0.0,
        jobs,
        threads_per_job: per_job,
        cells_finished: 0,
        git_commit: git_commit(),
        cpu: Some(format!(
            "{} ({})",
            super::machine::cpu_model(),
            super::machine::isa()
        )),
    };
    progress.log(&format!(
        "experiment {} ({}): {} cells, {} selected, {} to run; {jobs} job(s) × {per_job} thread(s); output {}",
        spec.name,
        spec.origin,
        spec.cells.len(),
        selected.len(),
        todo.len(),
        out.display()
    ));
    if jobs > threads {
        progress.log(&format!(
            "note: {jobs} jobs on {threads} threads; each job gets 1 thread"
        ));
    }
    record_session(out, &session)?;
    let sources = reuse::sources(spec, out, &opts.reuse);
    if !sources.is_empty() {
        progress.log(&format!(
            "reusing finished cells and datasets with equal settings from {}",
            sources
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }

    // Datasets first: shared per task × demo setting, collected with every thread.
    let mut needed: Vec<(String, String)> = Vec::new();
    for &i in &todo {
        let c = &spec.cells[i];
        if !needed.contains(&(c.task.clone(), c.demo.clone())) {
            needed.push((c.task.clone(), c.demo.clone()));
        }
    }
    for (task, demo_name) in &needed {
        let demo = spec
            .demos
            .iter()
            .find(|d| d.name == *demo_name)
            .expect("spec demo");
        let tc = Instant::now();
        let mut logs = Vec::new();
        let label = format!("collect {task}/{demo_name}");
        let stats = {
            let p = &mut progress;
            ensure_dataset(
                out,
                task,
                demo,
                threads,
                &sources,
                &mut |m| logs.push(m),
                &mut |d, n| p.main_stage(Some(format!("{label}: {d}/{n} episodes"))),
            )?
        };
        for m in logs {
            progress.log(&m);
        }
        progress.main_stage(None);
        progress.log(&format!(
            "data {task}/{demo_name}: {} episodes, {} steps, expert success {:.0}%, perturbed steps {:.0}%, recovery episodes {:.0}% ({:.1} s)",
            stats.episodes,
            stats.steps,
            100.0 * stats.expert_success_rate,
            100.0 * stats.perturbed_step_fraction,
            100.0 * stats.recovery_episode_fraction,
            tc.elapsed().as_secs_f64()
        ));
    }

    let queue = Mutex::new(todo);
    let stop_flag = AtomicBool::new(false);
    let (tx, rx) = mpsc::channel::<Event>();
    let mut first_error: Option<String> = None;
    let mut stopped = false;
    std::thread::scope(|scope| {
        for job in 0..jobs {
            let tx = tx.clone();
            let (queue, stop_flag) = (&queue, &stop_flag);
            let stop_rules = opts.stop;
            let sources = &sources;
            scope.spawn(move || {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(per_job)
                    .thread_name(move |i| format!("experiment-job{job}-{i}"))
                    .start_handler(|_| crosta_core::threads::flush_denormals_on_this_thread())
                    .build();
                let pool = match pool {
                    Ok(p) => p,
                    Err(e) => {
                        stop_flag.store(true, Ordering::SeqCst);
                        let _ = tx.send(Event::Log(format!(
                            "job {job}: cannot start its thread pool: {e}"
                        )));
                        return;
                    }
                };
                while !stop_flag.load(Ordering::SeqCst) {
                    let Some(idx) = queue.lock().expect("queue lock").pop_front() else {
                        break;
                    };
                    let rep = Reporter {
                        tx: tx.clone(),
                        job,
                        cell: idx,
                    };
                    let res = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        pool.install(|| run_cell(spec, out, idx, stop_rules, sources, &rep))
                    }));
                    let outcome = match res {
                        Ok(Ok(o)) => Ok(o),
                        Ok(Err(e)) => Err(format!("{e:#}")),
                        Err(p) => Err(format!(
                            "{}: panicked: {}",
                            spec.cells[idx].id(),
                            panic_text(p)
                        )),
                    };
                    if outcome != Ok(Outcome::Finished) {
                        stop_flag.store(true, Ordering::SeqCst);
                    }
                    let _ = tx.send(Event::Ended {
                        job,
                        cell: idx,
                        outcome,
                    });
                }
            });
        }
        drop(tx);
        loop {
            match rx.recv_timeout(Duration::from_secs(1)) {
                Ok(Event::Stage {
                    job,
                    cell,
                    text,
                    fraction,
                }) => progress.stage(job, cell, text, fraction),
                Ok(Event::Log(m)) => progress.log(&m),
                Ok(Event::Ended { job, cell, outcome }) => {
                    let frac = cell_state(spec, out, &spec.cells[cell]).fraction();
                    progress.ended(job, cell, frac);
                    match outcome {
                        Ok(Outcome::Finished) => {
                            session.cells_finished += 1;
                            progress.log(&format!("{}: done", spec.cells[cell].id()));
                        }
                        Ok(Outcome::Stopped) => stopped = true,
                        Err(e) => {
                            progress.log(&format!("error: {e}"));
                            first_error.get_or_insert(e);
                        }
                    }
                    session.wall_seconds = t0.elapsed().as_secs_f64();
                    if let Err(e) = record_session(out, &session)
                        .and_then(|_| write_report(spec, out).map(|_| ()))
                    {
                        progress.log(&format!("warning: could not rewrite the report: {e:#}"));
                    }
                }
                Err(mpsc::RecvTimeoutError::Timeout) => progress.tick(),
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
        }
    });
    progress.finish();
    session.wall_seconds = t0.elapsed().as_secs_f64();
    record_session(out, &session)?;
    let results = write_report(spec, out)?;
    if let Some(e) = first_error {
        bail!("{e}");
    }
    if stopped {
        eprintln!("stopped early by a --stop-after-* hook; run again to continue");
    }
    eprintln!(
        "{}/{} cells done{}; wrote {}/report.md and results.json ({:.0} s this session)",
        results.cells_done,
        results.cells_total,
        if results.complete { "" } else { " (PARTIAL)" },
        out.display(),
        session.wall_seconds
    );
    Ok(results)
}
