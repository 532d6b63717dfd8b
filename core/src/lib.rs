//! propguard-core: the pure pieces every part of PropGuard agrees on.
//!
//! Nothing here does I/O, spawns threads or reads a clock. Frames follow
//! MAVLink: world NED, body FRD, and a rotation `R` maps body → world.
//! Units are in names (`thrust_n`, `rate_rad_s`, `dt_s`).
//!
//! It holds the whole decision core that the daemon flies and every
//! evaluation measures: [`state`] assembles telemetry into a state on vehicle
//! time, [`detector`] is the fault-detector interface (residual, LSTM,
//! fused), [`identification`] learns the residual model in flight,
//! [`policy`] is the policy step, and [`supervisor::Supervisor`] is the state
//! machine that turns all of it into motor commands. Model inference is a
//! trait ([`policy::PolicyModel`], [`detect::WindowClassifier`]); ONNX
//! Runtime implements it in the daemon, the trainer's networks in train/.

pub mod actuation;
pub mod airframe;
pub mod control;
pub mod detect;
pub mod detector;
pub mod envelope;
pub mod frame;
pub mod identification;
pub mod model_based;
pub mod motors;
pub mod observation;
pub mod policy;
pub mod resume;
pub mod shown_target;
pub mod state;
pub mod supervisor;
pub mod symmetry;
pub mod target_boost;
pub mod target_ramp;
pub mod target_trim;

pub use airframe::{Airframe, AirframeError};
pub use motors::{Motor, MotorHealth, Spin};
