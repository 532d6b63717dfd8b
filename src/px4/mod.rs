//! PX4 takeover through its uXRCE-DDS bridge (issue 30): PX4 ≥ 1.14 takes no
//! motor override over MAVLink, so the daemon drives PX4's motors in offboard
//! mode with direct actuator control, sent as uORB messages over the bridge.
//!
//! - [`msgs`]: the messages, as PX4's `msg/*.msg` define them (checked by
//!   `tests/px4_msgs.rs` against the copies in `px4/msg/`).
//! - [`motor_map`]: PX4's motor order from its `CA_*` parameters.
//! - [`offboard`]: what to send, tick by tick: proof of life while watching,
//!   the switch to offboard and the motor setpoints while taking over,
//!   silence on release.
//! - [`setup`]: refuses a PX4 whose own failsafes would fight a takeover
//!   (flight termination on tilt, its motor-failure failsafe).
//!
//! Not built yet: the transport to the bridge (a DDS participant beside the
//! Micro XRCE-DDS Agent), and its wiring into the session; the daemon still
//! flies PX4 with `--engage never`.

pub mod motor_map;
pub mod msgs;
pub mod offboard;
pub mod setup;
