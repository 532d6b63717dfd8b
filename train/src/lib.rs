//! propguard-train: everything that produces a model or a number about one.
//!
//! PPO on the vectorized batch environment of propguard-sitl, with
//! hand-written networks ([`nn`]); the recovery environment ([`env`]);
//! evaluation campaigns ([`eval`]) on the vehicle of [`vehicle`]; ONNX export ([`onnx`]) and plots ([`plot`]).
//!
//! # Where a training epoch's time goes (measured, 2-core machine, 2026-12)
//! One PPO update = 256 vehicles × 256 steps = 65,536 environment steps
//! (262,144 physics steps), then 5 epochs of minibatch-8192 updates of the
//! policy and the value network. Averaged over the 4-motor (85 updates) and
//! 2-motor (527 updates) runs of the committed models, with two or three
//! trainings sharing the two cores:
//! - rollout 0.36–0.39 s (≈ 28 %): of it, the physics is ≈ 8 ms (the batch
//!   steps 31.8 M vehicle-physics-steps/s, `propguard-sitl bench`); the rest
//!   is the per-vehicle observation, PD and allocation code and two network
//!   forwards, run on one thread;
//! - PPO update 0.92–0.93 s (≈ 72 %): ≈ 700 k sample-passes/s for policy +
//!   value forward+backward+Adam, in line with DESIGN.md's 750 k for one
//!   network — the update is the lever, the physics is not.
//!
//! So a 12 M-step 4-motor policy trains in ≈ 4.5 min, 40 M steps of the
//! 3-motor policy in ≈ 15 min and 100 M steps of the 2-motor in ≈ 33 min.

pub mod detection;
pub mod env;
pub mod eval;
pub mod flight_plot;
pub mod fly;
pub mod lstm;
pub mod nn;
pub mod onnx;
pub mod plot;
pub mod ppo;
pub mod record_plot;
pub mod system;
pub mod vehicle;
