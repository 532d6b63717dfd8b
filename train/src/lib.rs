//! propguard-train: everything that produces a model or a number about one.
//!
//! PPO on the vectorized batch environment of propguard-sitl, with
//! hand-written networks ([`nn`]); the recovery environment ([`env`]);
//! evaluation campaigns ([`eval`]).

pub mod env;
pub mod eval;
pub mod nn;
pub mod onnx;
pub mod plot;
pub mod ppo;
