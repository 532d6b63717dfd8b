//! The pure decision core: synchronous, deterministic, vehicle time injected.
//! [`state`] assembles telemetry into a state, [`detector`] is the detector
//! interface, [`identification`] learns the residual model in flight, [`supervisor`] is the state machine that turns verdicts and
//! policies into motor commands.

pub mod detector;
pub mod identification;
pub mod state;
pub mod supervisor;

#[cfg(test)]
mod tests;
