//! propguard: the companion-computer daemon that detects propeller failures
//! and takes over the motors with the matching recovery policy.
//!
//! This is the skeleton of the foundation issue: the decision core, link and
//! actuator edges arrive with the daemon issue. What exists is the start-up
//! contract: a typed configuration validated before anything talks MAVLink.

use propguard_core::Airframe;

/// What the daemon is configured to fly.
#[derive(Debug, Clone)]
pub struct Config {
    /// The vehicle's physical parameters.
    pub airframe: Airframe,
}

impl Config {
    /// Configuration for an airframe preset or TOML file.
    pub fn for_airframe(name_or_path: &str) -> Result<Config, propguard_core::AirframeError> {
        Ok(Config {
            airframe: Airframe::resolve(name_or_path)?,
        })
    }
}
