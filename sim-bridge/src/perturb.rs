//! The paper's perturbation scheme: with probability p per episode, at a random time, for n
//! consecutive steps the expert's view of object/goal poses is offset; afterwards it sees the truth.
//! One sampler for every backend: the windows are planned here from the episode seed; the
//! triggers read [`ExpertFlags`] (from the privileged view on embedded tasks, reported by the
//! Python expert on ManiSkill, which then offsets its own view by the window).

use crate::env::{FailureKind, WorldView};
use crate::error::{Result, SimError};
use crate::kinematics::tool_pose;
use crate::rng::SplitMix64;
use serde::{Deserialize, Serialize};

/// Which poses a perturbation window offsets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum PerturbTarget {
    /// The object while it is not held, the goals while it is (resolved when the window opens).
    Auto,
    /// The manipulated object.
    Object,
    /// The goals (slot or zones).
    Goal,
    /// Object and goals, by the same offset.
    Both,
}

/// What opens the first window of an episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum PerturbTrigger {
    /// At a step drawn from `start_range`.
    Time,
    /// `delay_range` steps after the gripper first comes within 0.2 m of the object (not held).
    NearObject,
    /// `delay_range` steps after the held object first comes within 0.2 m of a goal.
    NearGoal,
    /// `NearObject` or `NearGoal` with equal chance.
    Mixed,
}

/// Perturbation settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PerturbConfig {
    /// Probability that an episode is perturbed at all.
    pub prob: f64,
    /// Windows per perturbed episode (each at least 5 steps after the previous one ends).
    pub windows: usize,
    /// What opens the first window.
    pub trigger: PerturbTrigger,
    /// Inclusive range of the first window's start step (trigger `Time`).
    pub start_range: (usize, usize),
    /// Inclusive range of steps between a proximity trigger firing and the window opening.
    pub delay_range: (usize, usize),
    /// Inclusive range of a window's length in steps.
    pub len_range: (usize, usize),
    /// Range of the position offset's magnitude (m); its direction is uniform.
    pub pos_offset: (f32, f32),
    /// Range of the heading offset's magnitude (rad); its sign is random.
    pub angle_offset: (f32, f32),
    /// What to offset.
    pub target: PerturbTarget,
}

impl Default for PerturbConfig {
    fn default() -> Self {
        PerturbConfig {
            prob: 0.5,
            windows: 1,
            trigger: PerturbTrigger::Mixed,
            start_range: (3, 35),
            delay_range: (0, 4),
            len_range: (8, 15),
            pos_offset: (0.05, 0.12),
            angle_offset: (0.1, 0.35),
            target: PerturbTarget::Auto,
        }
    }
}

impl PerturbConfig {
    /// No perturbations (clean demonstrations).
    pub fn none() -> Self {
        PerturbConfig {
            prob: 0.0,
            ..Default::default()
        }
    }

    /// Every episode perturbed, otherwise default settings.
    pub fn always() -> Self {
        PerturbConfig {
            prob: 1.0,
            ..Default::default()
        }
    }

    /// Check the ranges.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: &str| Err(SimError::InvalidOption(format!("perturbation: {m}")));
        if !(0.0..=1.0).contains(&self.prob) {
            return bad("prob must lie in [0, 1]");
        }
        let (s, l, d) = (self.start_range, self.len_range, self.delay_range);
        if s.0 > s.1 || l.0 > l.1 || d.0 > d.1 {
            return bad("ranges must be (lo, hi) with lo <= hi");
        }
        if self.len_range.0 == 0 && self.windows > 0 && self.prob > 0.0 {
            return bad("window length must be at least 1");
        }
        let (a, b) = self.pos_offset;
        let (c, d) = self.angle_offset;
        if !(a.is_finite() && b.is_finite() && c.is_finite() && d.is_finite())
            || a > b
            || c > d
            || a < 0.0
            || c < 0.0
        {
            return bad("offset ranges must be finite, non-negative, lo <= hi");
        }
        Ok(())
    }
}

/// One perturbation window of an episode.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PerturbWindow {
    /// First perturbed step.
    pub start: usize,
    /// Number of perturbed steps.
    pub len: usize,
    /// What was offset (`Auto` is resolved once the window opens).
    pub target: PerturbTarget,
    /// Position offset x (m).
    pub dx: f32,
    /// Position offset y (m).
    pub dy: f32,
    /// Heading offset (rad).
    pub dtheta: f32,
}

impl PerturbWindow {
    /// Whether step `t` lies in the window.
    pub fn contains(&self, t: usize) -> bool {
        t >= self.start && t < self.start.saturating_add(self.len)
    }
}

/// Distance (m) from the gripper to the object that fires `NearObject`.
const NEAR_OBJECT: f32 = 0.2;
/// Distance (m) from the held object to a goal that fires `NearGoal`.
const NEAR_GOAL: f32 = 0.2;

/// What the perturber's triggers (and `Auto` targets) see at a step, and what an expert
/// reports with its action: read from the privileged view on the embedded tasks, reported by
/// the Python expert on ManiSkill.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ExpertFlags {
    /// The gripper holds the object.
    pub holding: bool,
    /// The tcp is near the object (and not holding it).
    pub near_object: bool,
    /// The held object is near its goal.
    pub near_goal: bool,
    /// A failure the expert detected this step.
    pub failure: Option<FailureKind>,
}

impl ExpertFlags {
    /// The trigger state of an embedded task's privileged view: gripper within
    /// `NEAR_OBJECT` of the object (not held), held object within `NEAR_GOAL` of a goal.
    pub fn of_view(view: &WorldView) -> Self {
        let near_object =
            !view.holding && (tool_pose(&view.q).pos() - view.object.pos()).norm() < NEAR_OBJECT;
        let near_goal = view.holding
            && view
                .goals
                .iter()
                .any(|g| (g.pos() - view.object.pos()).norm() < NEAR_GOAL);
        ExpertFlags {
            holding: view.holding,
            near_object,
            near_goal,
            failure: None,
        }
    }
}

/// Offsets the poses `w` targets in `view` (object, goals or both; `Auto` must be resolved).
pub fn offset_view(view: &mut WorldView, w: &PerturbWindow) {
    let (obj, goal) = match w.target {
        PerturbTarget::Object => (true, false),
        PerturbTarget::Goal => (false, true),
        _ => (true, true),
    };
    if obj {
        view.object = view.object.offset(w.dx, w.dy, w.dtheta);
    }
    if goal {
        for g in view.goals.iter_mut() {
            *g = g.offset(w.dx, w.dy, w.dtheta);
        }
    }
}

/// Plans an episode's windows from a seed (the one perturbation sampler of every backend);
/// [`Perturber::window_at`] opens them as triggers fire.
#[derive(Clone, Debug)]
pub struct Perturber {
    windows: Vec<PerturbWindow>,
    /// First window's trigger (resolved: never `Mixed`) and delay after it fires.
    trigger: PerturbTrigger,
    delay: usize,
    /// Gaps between consecutive windows.
    gaps: Vec<usize>,
}

impl Perturber {
    /// The windows for one episode, fully determined by `cfg` and `seed`; start steps of
    /// triggered windows are fixed once their trigger fires (`usize::MAX` until then).
    pub fn new(cfg: &PerturbConfig, seed: u64) -> Self {
        let mut rng = SplitMix64::stream(seed, 7);
        let mut windows = Vec::new();
        let mut gaps = Vec::new();
        let mut trigger = cfg.trigger;
        if trigger == PerturbTrigger::Mixed {
            trigger = if rng.chance(0.5) {
                PerturbTrigger::NearObject
            } else {
                PerturbTrigger::NearGoal
            };
        }
        let delay = rng.int(cfg.delay_range.0, cfg.delay_range.1);
        let start0 = rng.int(cfg.start_range.0, cfg.start_range.1);
        if cfg.windows > 0 && rng.chance(cfg.prob) {
            for i in 0..cfg.windows {
                let len = rng.int(cfg.len_range.0, cfg.len_range.1);
                let mag = rng.range(cfg.pos_offset.0, cfg.pos_offset.1);
                let dir = rng.range(0.0, std::f32::consts::TAU);
                let ang = rng.range(cfg.angle_offset.0, cfg.angle_offset.1);
                let sign = if rng.chance(0.5) { 1.0 } else { -1.0 };
                let start = if i == 0 && trigger == PerturbTrigger::Time {
                    start0
                } else {
                    usize::MAX
                };
                windows.push(PerturbWindow {
                    start,
                    len,
                    target: cfg.target,
                    dx: mag * dir.cos(),
                    dy: mag * dir.sin(),
                    dtheta: sign * ang,
                });
                gaps.push(rng.int(5, 30));
            }
        }
        Perturber {
            windows,
            trigger,
            delay,
            gaps,
        }
    }

    /// The window open at step `t`, if any: fixes the start steps of windows whose trigger
    /// fired by `flags` (the trigger state at this step) and resolves an `Auto` target by
    /// `flags.holding` when its window opens. Every backend plans through this.
    pub fn window_at(&mut self, t: usize, flags: &ExpertFlags) -> Option<PerturbWindow> {
        if let Some(first) = self.windows.first_mut() {
            if first.start == usize::MAX {
                let fired = match self.trigger {
                    PerturbTrigger::NearObject => flags.near_object,
                    PerturbTrigger::NearGoal => flags.near_goal,
                    _ => false,
                };
                if fired {
                    first.start = t + self.delay;
                }
            }
        }
        for i in 1..self.windows.len() {
            let prev = self.windows[i - 1];
            if prev.start != usize::MAX && self.windows[i].start == usize::MAX {
                self.windows[i].start = prev.start + prev.len + self.gaps[i - 1];
            }
        }
        let w = self.windows.iter_mut().find(|w| w.contains(t))?;
        if w.target == PerturbTarget::Auto {
            w.target = if flags.holding {
                PerturbTarget::Goal
            } else {
                PerturbTarget::Object
            };
        }
        Some(*w)
    }

    /// Offset `view` in place if its step lies in a window; returns whether it did (the
    /// embedded tasks' use of [`Perturber::window_at`], triggers read from the view).
    pub fn apply(&mut self, view: &mut WorldView) -> bool {
        let flags = ExpertFlags::of_view(view);
        match self.window_at(view.t, &flags) {
            Some(w) => {
                offset_view(view, &w);
                true
            }
            None => false,
        }
    }

    /// The planned windows (start `usize::MAX` while not yet triggered; `Auto` targets resolved
    /// once a window opens).
    pub fn windows(&self) -> &[PerturbWindow] {
        &self.windows
    }
}
