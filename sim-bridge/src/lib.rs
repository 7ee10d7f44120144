//! `crosta-sim`: the `Env` trait, the one rollout layer every simulator plugs into (the
//! registry of simulators, `BatchEnv` / `VecEnv`, the collector, the evaluator), and the
//! embedded pure-Rust planar task suite (arm, contact, renderer, tasks, experts,
//! perturbations, demonstration collection).

#![warn(missing_docs)]

pub mod batch_env;
pub mod bench;
pub mod collect;
pub mod collect_dataset;
pub mod contact;
pub mod env;
pub mod error;
pub mod eval;
pub mod expert;
pub mod geom;
pub mod joints;
pub mod kinematics;
#[cfg(feature = "maniskill")]
pub mod maniskill;
pub mod masking;
pub mod perturb;
pub mod planar;
pub mod policy_runner;
pub mod registry;
pub mod render;
pub mod rng;
pub mod tasks;
pub mod vec_env;

pub use batch_env::{BatchEnv, LocalEnvs, Stepped};
pub use bench::bench_rollout;
pub use collect::{collect_episode, collect_episode_on, Episode, ExpertEnv};
pub use env::{Env, FailureKind, Frames, Observation, StepInfo, StepResult, WorldView};
pub use error::{Result, SimError};
pub use expert::{Expert, PegExpert, RecallExpert};
pub use geom::{Pose2, Vec2};
pub use perturb::{
    ExpertFlags, PerturbConfig, PerturbTarget, PerturbTrigger, PerturbWindow, Perturber,
};
pub use planar::PlanarEnv;
pub use registry::{
    backend_of, list_tasks, make_env, make_expert, make_planar, simulator_of, Backend, BackendInfo,
    EnvOptions, SimBackend, Simulator, TaskInfo,
};
pub use tasks::TaskKind;
pub use vec_env::{BatchObs, BatchPolicy, BatchStep, EpisodeStats, EvalStats, Schedule, VecEnv};

#[cfg(test)]
mod suite_tests;
