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
//! - [`edge`]: what the daemon must read from a PX4 before it may take it
//!   over, and the takeover tick by tick (the session's PX4 actuator edge).
//! - [`cdr`], [`bridge`]: the messages' bytes and the DDS participant that
//!   publishes them beside the Micro XRCE-DDS Agent (`px4-dds` feature).

pub mod bridge;
pub mod cdr;
pub mod edge;
pub mod motor_map;
pub mod msgs;
pub mod offboard;
pub mod setup;
