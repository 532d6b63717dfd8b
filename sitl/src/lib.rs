//! propguard-sitl: honest quadrotor physics with motor failures, a built-in
//! flight controller, and (in the binary) a MAVLink SITL.
//!
//! Every force and torque on the body comes from a working motor (thrust,
//! rotor drag reaction, rotor gyroscopic and spin-up torques), from the air
//! (linear and rotational drag, wind), from gravity or from the ground.
//! Nothing else moves the vehicle.

pub mod batch;
pub mod bench;
pub mod demo;
pub mod disturbance;
pub mod failure;
pub mod fc;
pub mod physics;
pub mod server;
pub mod sim;
pub mod truth_log;

pub use batch::BatchSim;
pub use failure::{Failure, FailureSchedule};
pub use physics::{BodyState, Contact, PhysicsParams};
pub use sim::{Sim, SimConfig, SimError};
