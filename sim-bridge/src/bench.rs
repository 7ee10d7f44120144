//! Rollout throughput measurement (`crosta bench rollout` wraps it): one environment on one
//! core, seeded pseudo-random actions, auto-reset on done.

use crate::error::Result;
use crate::registry::{make_env, EnvOptions};
use crate::rng::SplitMix64;
use std::time::Instant;

/// Environment steps per second for `steps` steps of task `id`, with or without the camera.
pub fn bench_rollout(id: &str, camera: bool, steps: usize) -> Result<f64> {
    let mut env = make_env(
        id,
        &EnvOptions {
            camera,
            ..Default::default()
        },
    )?;
    let a_dim = env.spec().action_dim;
    let mut rng = SplitMix64::new(1234);
    let actions: Vec<f32> = (0..a_dim * 997).map(|_| rng.range(-1.0, 1.0)).collect();
    let mut seed = 0;
    env.reset(seed);
    let t0 = Instant::now();
    for s in 0..steps {
        let k = (s % 997) * a_dim;
        let r = env.step(&actions[k..k + a_dim])?;
        if r.done() {
            seed += 1;
            env.reset(seed);
        }
        std::hint::black_box(&r.obs);
    }
    let dt = t0.elapsed().as_secs_f64().max(1e-9);
    Ok(steps as f64 / dt)
}
