//! propguard-core: the pure pieces every part of PropGuard agrees on.
//!
//! Nothing here does I/O, spawns threads or reads a clock. Frames follow
//! MAVLink: world NED, body FRD, and a rotation `R` maps body → world.
//! Units are in names (`thrust_n`, `rate_rad_s`, `dt_s`).

pub mod actuation;
pub mod airframe;
pub mod control;
pub mod detect;
pub mod frame;
pub mod motors;
pub mod observation;
pub mod shown_target;
pub mod symmetry;
pub mod target_boost;
pub mod target_ramp;
pub mod target_trim;

pub use airframe::{Airframe, AirframeError};
pub use motors::{Motor, MotorHealth, Spin};
