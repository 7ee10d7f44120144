//! A spinning fork-join team for the short parallel sections of a policy step or a mid-sized
//! matrix product, started from a thread outside the rayon pool.
//!
//! Why not rayon here: a call from outside the pool injects its jobs and puts the caller to
//! sleep on a latch, and idle workers sleep too, so every parallel section pays two wake-ups
//! (tens of µs). A (16×512)·(512×512) product is ~30 µs of work on one core; through rayon its
//! two-thread median was slower than one thread. The team instead runs part of the work on the
//! calling thread, and its helpers (`num_threads() − 1` of them, so caller + helpers never
//! exceed the pool size) spin for a short while after each section before they park, as
//! OpenMP runtimes do. Parts are claimed from an atomic counter, so a descheduled helper's
//! share is taken over by the others, and the caller waits only for helpers that joined the
//! section before it closed: a helper not scheduled by then skips it (on a shared machine
//! the caller otherwise waited, every section, for a helper the OS had not run yet).
//!
//! Only one section runs on the team at a time; a second caller meanwhile (or a caller inside a
//! rayon worker or inside a section) gets rayon or a serial loop instead, so threads never
//! multiply: `threads::in_worker()` is true inside a section.

use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// How long an idle helper spins (checking for a new section) before it parks.
const SPIN: Duration = Duration::from_micros(300);

thread_local! {
    /// True on team helpers, and on a caller while its section runs.
    static IN_SECTION: Cell<bool> = const { Cell::new(false) };
}

/// True on a team helper or inside a running section (kernels must then stay serial).
pub fn in_section() -> bool {
    IN_SECTION.with(|c| c.get())
}

/// The section being run: a type-erased `&dyn Fn(usize)` borrowed from the caller's stack
/// (the caller does not return before every helper is done with it).
#[derive(Clone, Copy)]
struct Job {
    f: *const (dyn Fn(usize) + Sync),
    parts: usize,
}

// SAFETY: the closure is Sync and outlives the section (see `run`).
unsafe impl Send for Job {}

struct Team {
    /// Held by the caller for the whole section.
    busy: Mutex<()>,
    job: Mutex<Option<Job>>,
    /// Bumped once per section (after `job` is written).
    epoch: AtomicU64,
    /// Next part to claim.
    next: AtomicUsize,
    /// Helpers that joined the current section and have not finished it.
    running: AtomicUsize,
    /// The epoch helpers may still join (0: the section is closed).
    open: AtomicU64,
    panicked: AtomicBool,
    sleeping: AtomicUsize,
    park: Mutex<()>,
    wake: Condvar,
}

impl Team {
    fn start(helpers: usize) -> &'static Team {
        let team: &'static Team = Box::leak(Box::new(Team {
            busy: Mutex::new(()),
            job: Mutex::new(None),
            epoch: AtomicU64::new(0),
            next: AtomicUsize::new(0),
            running: AtomicUsize::new(0),
            open: AtomicU64::new(0),
            panicked: AtomicBool::new(false),
            sleeping: AtomicUsize::new(0),
            park: Mutex::new(()),
            wake: Condvar::new(),
        }));
        for i in 0..helpers {
            std::thread::Builder::new()
                .name(format!("crosta-team-{i}"))
                .spawn(move || team.helper_loop())
                .expect("cannot spawn a team helper thread");
        }
        team
    }

    /// Claims and runs parts until none are left.
    fn drain(&self, job: Job) {
        loop {
            let i = self.next.fetch_add(1, Ordering::Relaxed);
            if i >= job.parts {
                break;
            }
            // SAFETY: the caller keeps the closure alive until `running` reaches zero.
            let f = unsafe { &*job.f };
            if catch_unwind(AssertUnwindSafe(|| f(i))).is_err() {
                self.panicked.store(true, Ordering::Relaxed);
            }
        }
    }

    fn helper_loop(&self) {
        crate::threads::flush_denormals_on_this_thread();
        IN_SECTION.with(|c| c.set(true));
        let mut seen = 0u64;
        loop {
            seen = self.wait_for_epoch(seen);
            // Join, then check the section is still open (SeqCst pairs with `run`'s close:
            // either the caller sees us in `running` and waits, or we see it closed and leave
            // the job, which may be gone, alone).
            self.running.fetch_add(1, Ordering::SeqCst);
            if self.open.load(Ordering::SeqCst) == seen {
                let job = self
                    .job
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .expect("job set");
                self.drain(job);
            }
            self.running.fetch_sub(1, Ordering::Release);
        }
    }

    /// Spins, then parks, until the epoch differs from `seen`; returns the new epoch.
    fn wait_for_epoch(&self, seen: u64) -> u64 {
        let t0 = Instant::now();
        let mut spins = 0u32;
        loop {
            let e = self.epoch.load(Ordering::Acquire);
            if e != seen {
                return e;
            }
            spins = spins.wrapping_add(1);
            if !spins.is_multiple_of(64) || t0.elapsed() < SPIN {
                std::hint::spin_loop();
                continue;
            }
            // Park. SeqCst pairs with `run`: either it sees us sleeping and notifies, or we
            // see its new epoch before waiting.
            let mut g = self.park.lock().unwrap_or_else(|e| e.into_inner());
            self.sleeping.fetch_add(1, Ordering::SeqCst);
            while self.epoch.load(Ordering::SeqCst) == seen {
                g = self.wake.wait(g).unwrap_or_else(|e| e.into_inner());
            }
            self.sleeping.fetch_sub(1, Ordering::SeqCst);
            return self.epoch.load(Ordering::Acquire);
        }
    }

    /// Runs `f(0..parts)` on the caller and the helpers; false if the team was busy.
    fn run(&self, parts: usize, f: &(dyn Fn(usize) + Sync)) -> bool {
        let Ok(_busy) = self.busy.try_lock() else {
            return false;
        };
        // SAFETY (lifetime erasure): this function does not return before the section is
        // closed and `running` is zero, i.e. before every helper that joined has stopped
        // touching `f` (a helper joining later sees the section closed and skips it).
        let f: *const (dyn Fn(usize) + Sync) = unsafe { std::mem::transmute(f) };
        let job = Job { f, parts };
        *self.job.lock().unwrap_or_else(|e| e.into_inner()) = Some(job);
        self.next.store(0, Ordering::Relaxed);
        self.panicked.store(false, Ordering::Relaxed);
        let epoch = self.epoch.load(Ordering::Relaxed) + 1;
        self.open.store(epoch, Ordering::SeqCst);
        self.epoch.store(epoch, Ordering::SeqCst);
        if self.sleeping.load(Ordering::SeqCst) > 0 {
            let _g = self.park.lock().unwrap_or_else(|e| e.into_inner());
            self.wake.notify_all();
        }
        IN_SECTION.with(|c| c.set(true));
        self.drain(job);
        IN_SECTION.with(|c| c.set(false));
        // Every part is claimed: close the section, then wait for the helpers that joined.
        self.open.store(0, Ordering::SeqCst);
        let mut spins = 0u32;
        while self.running.load(Ordering::Acquire) != 0 {
            spins = spins.wrapping_add(1);
            if spins < 1 << 16 {
                std::hint::spin_loop();
            } else {
                std::thread::yield_now();
            }
        }
        if self.panicked.load(Ordering::Relaxed) {
            panic!("a parallel section panicked on a team thread");
        }
        true
    }
}

/// The process-wide team, sized `num_threads() − 1` when first used (`None` with one thread).
fn team() -> Option<&'static Team> {
    static TEAM: OnceLock<Option<&'static Team>> = OnceLock::new();
    *TEAM.get_or_init(|| {
        let helpers = crate::threads::num_threads().saturating_sub(1);
        (helpers > 0).then(|| Team::start(helpers))
    })
}

/// Runs `f(i)` for every `i` in `0..parts`, spread over the calling thread and the team when
/// called outside any rayon worker or section; otherwise through rayon (team busy) or serially
/// (inside a worker or section). Each part runs exactly once.
pub fn par_parts(parts: usize, f: impl Fn(usize) + Sync) {
    if parts <= 1 || crate::threads::in_worker() {
        (0..parts).for_each(f);
        return;
    }
    if let Some(t) = team() {
        if t.run(parts, &f) {
            return;
        }
        use rayon::prelude::*;
        (0..parts).into_par_iter().for_each(&f);
        return;
    }
    (0..parts).for_each(f);
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU32;

    #[test]
    fn every_part_runs_once_over_many_sections() {
        for round in 0..2000usize {
            let parts = 1 + round % 9;
            let hits: Vec<AtomicU32> = (0..parts).map(|_| AtomicU32::new(0)).collect();
            par_parts(parts, |i| {
                hits[i].fetch_add(1, Ordering::Relaxed);
            });
            assert!(
                hits.iter().all(|h| h.load(Ordering::Relaxed) == 1),
                "round {round}"
            );
            if round % 500 == 0 {
                // Let the helpers park, so waking them is exercised too.
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    }

    #[test]
    fn nested_sections_and_concurrent_callers_stay_correct() {
        let total = AtomicUsize::new(0);
        std::thread::scope(|s| {
            for _ in 0..3 {
                s.spawn(|| {
                    for _ in 0..200 {
                        par_parts(4, |_| {
                            par_parts(3, |_| {
                                total.fetch_add(1, Ordering::Relaxed);
                            });
                        });
                    }
                });
            }
        });
        assert_eq!(total.load(Ordering::Relaxed), 3 * 200 * 4 * 3);
    }

    #[test]
    fn a_panicking_part_panics_the_caller_and_the_team_recovers() {
        let r = catch_unwind(|| {
            par_parts(4, |i| {
                if i == 3 {
                    panic!("part 3 fails");
                }
            })
        });
        assert!(r.is_err());
        let n = AtomicUsize::new(0);
        par_parts(5, |_| {
            n.fetch_add(1, Ordering::Relaxed);
        });
        assert_eq!(n.load(Ordering::Relaxed), 5);
    }
}
