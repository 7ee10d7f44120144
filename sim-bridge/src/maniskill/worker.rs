//! One ManiSkill worker process: the venv's python running `python/maniskill_worker.py`,
//! holding `count` envs, driven over its stdin/stdout with length-prefixed messages (a JSON
//! header and one raw blob; see the Python file). No pyo3 here: the parent never starts an
//! interpreter, and `std::process::Command` spawns with fork+exec, so nothing multithreaded is
//! ever forked into running Python.
//!
//! A worker's stderr is forwarded to ours and its last lines kept, so a worker that dies (killed,
//! segfault, Python abort) is reported with how it ended and what it printed last. Replies are
//! read by a thread of their own and waited for with a deadline ([`Worker::timeout`], default
//! [`DEFAULT_TIMEOUT_S`], env var `CROSTA_WORKER_TIMEOUT_S`): a worker that neither answers nor
//! dies (Python stuck) is killed and reported like a dead one, so crosta never hangs on it.
//! The deadline counts only time in which both could run: while the worker is stopped
//! (SIGSTOP, `T` in `/proc`) or this process was suspended (a wait slice that took far longer
//! than asked), the clock stands still — pausing a study to take a benchmark must not kill it.

use super::env::{build_spec, Layout};
use super::python::{BRIDGE_SRC, EXPERT_SRC, TASK_EXPERTS};
use super::venv::VenvInfo;
use crate::error::{Result, SimError};
use crosta_core::EnvSpec;
use serde_json::{json, Value};
use std::collections::VecDeque;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Source of the worker's main loop.
const WORKER_SRC: &str = include_str!("../../python/maniskill_worker.py");

/// Lines of a dead worker's stderr kept for its report.
const STDERR_LINES: usize = 8;

/// Seconds a worker may take to answer one request before it is killed (generous: creating a
/// ManiSkill env with cameras under the CPU renderer takes tens of seconds on a loaded machine).
pub const DEFAULT_TIMEOUT_S: f64 = 120.0;

/// Env var overriding [`DEFAULT_TIMEOUT_S`].
pub const TIMEOUT_ENV: &str = "CROSTA_WORKER_TIMEOUT_S";

/// The per-request deadline: `CROSTA_WORKER_TIMEOUT_S` when set, else [`DEFAULT_TIMEOUT_S`].
pub fn request_timeout() -> Result<Duration> {
    parse_timeout(std::env::var(TIMEOUT_ENV).ok().as_deref())
}

/// The deadline given by the text of `CROSTA_WORKER_TIMEOUT_S` (positive seconds; None: the
/// default).
pub fn parse_timeout(text: Option<&str>) -> Result<Duration> {
    let Some(text) = text else {
        return Ok(Duration::from_secs_f64(DEFAULT_TIMEOUT_S));
    };
    match text.trim().parse::<f64>() {
        Ok(s) if s > 0.0 && s < 1e9 => Ok(Duration::from_secs_f64(s)),
        _ => Err(SimError::InvalidOption(format!(
            "{TIMEOUT_ENV}: expected a positive number of seconds, got '{text}'"
        ))),
    }
}

/// One message read by the reply thread (header bytes, blob); `None` when the pipe ended.
type Frame = Option<(Vec<u8>, Vec<u8>)>;

/// What every worker of a pool is made with.
#[derive(Clone, Debug)]
pub struct WorkerConfig {
    /// The venv whose python runs the worker.
    pub venv: VenvInfo,
    /// ManiSkill env id (no `maniskill:` prefix).
    pub env_id: String,
    /// Step limit override.
    pub max_episode_steps: Option<usize>,
    /// Camera image side (cameras on) or None.
    pub image_size: Option<usize>,
}

/// A running worker process.
pub struct Worker {
    child: Child,
    to: ChildStdin,
    /// Messages from the reply thread (it reads the worker's stdout).
    replies: Receiver<Frame>,
    /// How long one request may take before the worker is killed.
    timeout: Duration,
    stderr_tail: Arc<Mutex<VecDeque<String>>>,
    stderr_thread: Option<std::thread::JoinHandle<()>>,
    /// Its envs' spec (what `make` reported).
    spec: Option<EnvSpec>,
    /// CPU seconds the process had used when its envs existed (imports, env creation).
    startup_cpu_s: f64,
}

/// A reply: header and blob.
pub type Reply = (Value, Vec<u8>);

/// Why a call failed: the worker raised for the whole command (it still runs), or the worker
/// is gone (its process ended or the pipe broke).
#[derive(Debug)]
pub enum CallError {
    /// Python raised; the last lines of the traceback.
    Raised(String),
    /// The process is gone; how it ended and its last stderr lines.
    Died(String),
}

impl CallError {
    /// The message, for reports.
    pub fn message(&self) -> &str {
        match self {
            CallError::Raised(m) | CallError::Died(m) => m,
        }
    }
}

impl std::fmt::Display for CallError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.message())
    }
}

impl Worker {
    /// Starts a worker process (without waiting for it); `make` it next.
    pub fn spawn(cfg: &WorkerConfig) -> Result<Worker> {
        let timeout = request_timeout()?;
        let dir = source_dir()?;
        let python = cfg.venv.root.join("bin/python");
        let vulkan = cfg
            .venv
            .vulkan_dir
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        let args = [
            dir.join("maniskill_worker.py").into_os_string(),
            dir.into_os_string(),
            cfg.venv.site_packages.clone().into_os_string(),
            vulkan.into(),
        ];
        let mut cmd = if cfg.image_size.is_some() && !super::render::render_active() {
            let prefix = super::render::render_prefix(&cfg.venv.root);
            super::render::CpuRender::locate(&prefix)?.command(&python, args)
        } else {
            let mut c = Command::new(&python);
            c.args(args);
            c
        };
        let mut child = cmd
            .env("OMP_NUM_THREADS", "1")
            .env("PYTHONUNBUFFERED", "1")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                SimError::External(format!(
                    "starting a ManiSkill worker ({}): {e}",
                    python.display()
                ))
            })?;
        let to = child.stdin.take().expect("piped stdin");
        let from = BufReader::new(child.stdout.take().expect("piped stdout"));
        let (tx, replies) = mpsc::channel();
        // Ends when the worker's stdout closes (the worker exited or was killed).
        std::thread::spawn(move || read_frames(from, tx));
        let err = child.stderr.take().expect("piped stderr");
        let stderr_tail = Arc::new(Mutex::new(VecDeque::new()));
        let tail = Arc::clone(&stderr_tail);
        let stderr_thread = std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(|l| l.ok()) {
                eprintln!("{line}");
                let mut t = tail.lock().unwrap_or_else(|p| p.into_inner());
                if !line.trim().is_empty() {
                    t.push_back(line);
                }
                if t.len() > STDERR_LINES {
                    t.pop_front();
                }
            }
        });
        Ok(Worker {
            child,
            to,
            replies,
            timeout,
            stderr_tail,
            stderr_thread: Some(stderr_thread),
            spec: None,
            startup_cpu_s: 0.0,
        })
    }

    /// Sends the `make` command for `count` envs (answer with [`Worker::finish_make`]).
    pub fn send_make(
        &mut self,
        cfg: &WorkerConfig,
        count: usize,
    ) -> std::result::Result<(), CallError> {
        let header = json!({
            "cmd": "make",
            "env_id": cfg.env_id,
            "control_mode": super::CONTROL_MODE,
            "max_episode_steps": cfg.max_episode_steps,
            "image_size": cfg.image_size,
            "count": count,
        });
        self.send(&header, &[])
    }

    /// Reads the `make` reply and records the envs' spec.
    pub fn finish_make(&mut self, cfg: &WorkerConfig) -> Result<()> {
        let ctx = |e: String| {
            SimError::External(format!(
                "creating ManiSkill env `{}` in a worker: {e}",
                cfg.env_id
            ))
        };
        let (h, _) = self.recv().map_err(|e| ctx(e.to_string()))?;
        let field = |k: &str| h.get(k).cloned().unwrap_or(Value::Null);
        let parse = || -> serde_json::Result<_> {
            let hz: f32 = serde_json::from_value(field("control_hz"))?;
            let steps: usize = serde_json::from_value(field("max_episode_steps"))?;
            let a: usize = serde_json::from_value(field("action_dim"))?;
            let p: Layout = serde_json::from_value(field("proprio_layout"))?;
            let e: Layout = serde_json::from_value(field("extero_layout"))?;
            let c: Vec<(String, usize, usize)> = serde_json::from_value(field("cameras"))?;
            Ok((hz, steps, a, p, e, c))
        };
        let (hz, steps, a, p, e, c) = parse().map_err(|e| ctx(format!("bad reply: {e}")))?;
        self.startup_cpu_s = h["startup_cpu_s"].as_f64().unwrap_or(0.0);
        self.spec = Some(build_spec(
            &cfg.env_id,
            cfg.image_size,
            (hz, steps, a),
            &p,
            &e,
            c,
        )?);
        Ok(())
    }

    /// CPU seconds the worker used to start (Python imports and its envs' creation).
    pub fn startup_cpu_s(&self) -> f64 {
        self.startup_cpu_s
    }

    /// Its envs' spec (after `finish_make`).
    pub fn spec(&self) -> &EnvSpec {
        self.spec.as_ref().expect("the worker's envs were made")
    }

    /// Starts a worker with `count` envs and waits until they exist.
    pub fn start(cfg: &WorkerConfig, count: usize) -> Result<Worker> {
        let mut w = Worker::spawn(cfg)?;
        w.send_make(cfg, count)
            .map_err(|e| SimError::External(format!("starting a ManiSkill worker: {e}")))?;
        w.finish_make(cfg)?;
        Ok(w)
    }

    /// Overrides the request deadline (from the next request on).
    pub fn set_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }

    /// The worker's process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends one message.
    pub fn send(&mut self, header: &Value, blob: &[u8]) -> std::result::Result<(), CallError> {
        let h = header.to_string();
        let mut msg = Vec::with_capacity(8 + h.len() + blob.len());
        msg.extend_from_slice(&(h.len() as u32).to_le_bytes());
        msg.extend_from_slice(&(blob.len() as u32).to_le_bytes());
        msg.extend_from_slice(h.as_bytes());
        msg.extend_from_slice(blob);
        let sent = self.to.write_all(&msg).and_then(|_| self.to.flush());
        sent.map_err(|_| self.died(None))
    }

    /// Reads one reply; a header with `error` is [`CallError::Raised`]. A worker that has not
    /// answered within its deadline is killed and reported as [`CallError::Died`].
    pub fn recv(&mut self) -> std::result::Result<Reply, CallError> {
        let pid = self.child.id();
        let waited = recv_charged(&self.replies, self.timeout, &mut || process_stopped(pid));
        let (h, blob) = match waited {
            Ok(Some(frame)) => frame,
            Ok(None) | Err(RecvTimeoutError::Disconnected) => return Err(self.died(None)),
            Err(RecvTimeoutError::Timeout) => return Err(self.died(Some(self.timeout))),
        };
        let header: Value = serde_json::from_slice(&h)
            .map_err(|e| CallError::Died(format!("ManiSkill worker sent a bad header: {e}")))?;
        if let Some(e) = header.get("error").and_then(|e| e.as_str()) {
            return Err(CallError::Raised(format!("Python raised:\n{e}")));
        }
        Ok((header, blob))
    }

    /// `send` then `recv`.
    pub fn call(&mut self, header: &Value, blob: &[u8]) -> std::result::Result<Reply, CallError> {
        self.send(header, blob)?;
        self.recv()
    }

    /// The worker is gone, or hung past `timed_out` and is killed now: waits for it and reports
    /// how it ended with its last stderr lines.
    fn died(&mut self, timed_out: Option<Duration>) -> CallError {
        let _ = self.child.kill();
        let status = self.child.wait();
        if let Some(t) = self.stderr_thread.take() {
            let _ = t.join();
        }
        let how = match (timed_out, status) {
            (Some(t), _) => format!(
                "did not answer within {} s ({TIMEOUT_ENV}) and was killed",
                t.as_secs_f64()
            ),
            (None, Ok(s)) => {
                use std::os::unix::process::ExitStatusExt;
                match (s.code(), s.signal()) {
                    (_, Some(sig)) => format!("died: killed by signal {sig}"),
                    (Some(c), _) => format!("died: exited with status {c}"),
                    _ => "died".to_string(),
                }
            }
            (None, Err(e)) => format!("died and could not be waited for ({e})"),
        };
        let tail = self.stderr_tail.lock().unwrap_or_else(|p| p.into_inner());
        let mut msg = format!("ManiSkill worker (pid {}) {how}", self.child.id());
        if !tail.is_empty() {
            msg.push_str("; its last stderr lines:\n");
            msg.push_str(&tail.iter().cloned().collect::<Vec<_>>().join("\n"));
        }
        CallError::Died(msg)
    }
}

/// Starts made by [`retry_start`] before it gives up.
pub const START_ATTEMPTS: usize = 3;

/// Runs `start` (a worker's replacement) until it succeeds, at most [`START_ATTEMPTS`] times,
/// so one failed start on a loaded machine does not end a long collection.
pub fn retry_start<T>(mut start: impl FnMut() -> Result<T>) -> Result<T> {
    let mut last = None;
    for attempt in 1..=START_ATTEMPTS {
        match start() {
            Ok(v) => return Ok(v),
            Err(e) => {
                if attempt < START_ATTEMPTS {
                    eprintln!("starting a replacement ManiSkill worker failed (attempt {attempt} of {START_ATTEMPTS}), trying again: {e}");
                }
                last = Some(e);
            }
        }
    }
    Err(last.expect("at least one attempt"))
}

/// How long one wait for a reply sleeps before it checks the clock again.
const WAIT_SLICE: Duration = Duration::from_millis(250);

/// A wait slice that took this many times [`WAIT_SLICE`] means this process was suspended.
const SUSPENDED_FACTOR: u32 = 8;

/// Receives from `rx`, timing out after `timeout` of *charged* waiting: a slice counts only when
/// this process was not suspended during it (it took about as long as asked) and `stopped()`
/// (the worker is stopped) is false after it.
fn recv_charged<T>(
    rx: &Receiver<T>,
    timeout: Duration,
    stopped: &mut dyn FnMut() -> bool,
) -> std::result::Result<T, RecvTimeoutError> {
    let mut charged = Duration::ZERO;
    loop {
        let slice = WAIT_SLICE
            .min(timeout.saturating_sub(charged))
            .max(Duration::from_millis(1));
        let started = Instant::now();
        match rx.recv_timeout(slice) {
            Err(RecvTimeoutError::Timeout) => {}
            other => return other,
        }
        let took = started.elapsed();
        if took > slice * SUSPENDED_FACTOR || stopped() {
            continue;
        }
        charged += took;
        if charged >= timeout {
            return Err(RecvTimeoutError::Timeout);
        }
    }
}

/// True when process `pid` is stopped (state `T` or `t` in `/proc/<pid>/stat`).
fn process_stopped(pid: u32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    // The state follows the command name, which is in parentheses and may hold spaces.
    stat.rsplit_once(')')
        .and_then(|(_, rest)| rest.split_whitespace().next())
        .is_some_and(|state| state == "T" || state == "t")
}

/// The reply thread: reads length-prefixed messages from the worker's stdout into `tx` until
/// the pipe ends (then sends `None`) or the worker is dropped.
fn read_frames(mut from: impl Read, tx: mpsc::Sender<Frame>) {
    loop {
        let mut head = [0u8; 8];
        let frame = from.read_exact(&mut head).ok().and_then(|_| {
            let hlen = u32::from_le_bytes(head[..4].try_into().expect("4 bytes")) as usize;
            let blen = u32::from_le_bytes(head[4..].try_into().expect("4 bytes")) as usize;
            let mut h = vec![0u8; hlen];
            let mut blob = vec![0u8; blen];
            from.read_exact(&mut h).ok()?;
            from.read_exact(&mut blob).ok()?;
            Some((h, blob))
        });
        let ended = frame.is_none();
        if tx.send(frame).is_err() || ended {
            return;
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        // Its envs hold nothing worth a clean close; a killed worker frees them at once.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The directory holding the worker's Python sources (written once per binary: its name has a
/// hash of the sources, files are written to temporary names and renamed into place).
fn source_dir() -> Result<PathBuf> {
    let mut files: Vec<(String, &str)> = vec![
        ("maniskill_worker.py".into(), WORKER_SRC),
        ("maniskill_bridge.py".into(), BRIDGE_SRC),
        ("maniskill_expert.py".into(), EXPERT_SRC),
    ];
    for (_, file, src) in TASK_EXPERTS {
        files.push((file.to_string_lossy().into_owned(), src));
    }
    use std::hash::{Hash, Hasher};
    let mut hash = std::collections::hash_map::DefaultHasher::new();
    files.hash(&mut hash);
    let user = std::env::var("USER").unwrap_or_else(|_| "user".into());
    let dir = std::env::temp_dir().join(format!(
        "crosta-maniskill-worker-{user}-{:016x}",
        hash.finish()
    ));
    let io = |p: &Path, e: std::io::Error| {
        SimError::External(format!(
            "writing the ManiSkill worker sources to {}: {e}",
            p.display()
        ))
    };
    std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
    for (name, src) in &files {
        let path = dir.join(name);
        if std::fs::read_to_string(&path).is_ok_and(|s| s == *src) {
            continue;
        }
        let tmp = dir.join(format!(".{name}.{}", std::process::id()));
        std::fs::write(&tmp, src).map_err(|e| io(&tmp, e))?;
        std::fs::rename(&tmp, &path).map_err(|e| io(&path, e))?;
    }
    Ok(dir)
}

#[cfg(test)]
mod deadline_tests {
    use super::*;

    #[test]
    fn a_stopped_worker_is_not_charged_and_a_silent_one_times_out() {
        let (tx, rx) = mpsc::channel::<u8>();
        let t = Duration::from_millis(300);
        // Silent, running: times out after about `t`.
        let started = Instant::now();
        assert_eq!(
            recv_charged(&rx, t, &mut || false),
            Err(RecvTimeoutError::Timeout)
        );
        assert!(started.elapsed() >= t);
        // Stopped for a while (longer than the deadline), then it answers: no timeout.
        let stop_until = Instant::now() + Duration::from_millis(900);
        let sender = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(1000));
            tx.send(7).unwrap();
        });
        let got = recv_charged(&rx, t, &mut || Instant::now() < stop_until);
        // Between the end of the stop (900 ms) and the answer (1000 ms) less than `t` passes.
        assert_eq!(got, Ok(7));
        sender.join().unwrap();
    }

    #[test]
    fn process_states_are_read_from_proc() {
        let mut child = Command::new("sleep").arg("30").spawn().unwrap();
        let pid = child.id();
        assert!(!process_stopped(pid));
        let signal = |sig: &str| {
            Command::new("kill")
                .args([sig, &pid.to_string()])
                .status()
                .unwrap();
            std::thread::sleep(Duration::from_millis(100));
        };
        signal("-STOP");
        assert!(process_stopped(pid));
        signal("-CONT");
        assert!(!process_stopped(pid));
        let _ = child.kill();
        let _ = child.wait();
        assert!(!process_stopped(u32::MAX));
    }
}
