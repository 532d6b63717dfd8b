//! The pure decision core: synchronous, deterministic, vehicle time injected.
//! [`state`] assembles telemetry into a state, [`detector`] is the detector
//! interface, [`supervisor`] is the state machine that turns verdicts and
//! policies into motor commands.

pub mod detector;
pub mod state;
pub mod supervisor;

#[cfg(test)]
mod tests;
