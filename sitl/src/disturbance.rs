//! Sensor noise and wind gusts, deterministic under a seed.
//!
//! Wind is a mean plus an Ornstein–Uhlenbeck gust per axis (a first-order
//! Gauss–Markov process, the discrete form of the Dryden model's low-pass
//! gust), updated once per control step. Noise is white and Gaussian on each
//! measured quantity, with the magnitudes of a small autopilot's EKF outputs.

use nalgebra::{UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// One standard deviation of the noise on each measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorNoise {
    /// Attitude (rad, per axis of a small rotation).
    pub attitude_rad: f64,
    /// Body rate (rad/s).
    pub rate_rad_s: f64,
    /// Position (m).
    pub position_m: f64,
    /// Velocity (m/s).
    pub velocity_m_s: f64,
}

impl Default for SensorNoise {
    /// 0.5° attitude, 0.02 rad/s gyro, 2 cm position, 3 cm/s velocity.
    fn default() -> Self {
        SensorNoise {
            attitude_rad: 0.5_f64.to_radians(),
            rate_rad_s: 0.02,
            position_m: 0.02,
            velocity_m_s: 0.03,
        }
    }
}

/// Wind: a steady part plus gusts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindConfig {
    /// Steady wind NED (m/s).
    pub mean_ned_m_s: Vector3<f64>,
    /// Standard deviation of the gust per axis (m/s).
    pub gust_std_m_s: f64,
    /// Correlation time of a gust (s).
    pub gust_time_s: f64,
}

impl Default for WindConfig {
    /// 2 m/s gusts with a 1 s correlation time, no steady wind.
    fn default() -> Self {
        WindConfig {
            mean_ned_m_s: Vector3::zeros(),
            gust_std_m_s: 2.0,
            gust_time_s: 1.0,
        }
    }
}

/// A Gaussian vector of independent components with standard deviation `std`.
pub fn gaussian3(rng: &mut ChaCha8Rng, std: f64) -> Vector3<f64> {
    let mut n = || -> f64 { rng.sample(StandardNormal) };
    Vector3::new(n(), n(), n()) * std
}

/// Advance the gust part of `wind` by `dt_s` and return the total wind.
pub fn step_wind(
    config: &WindConfig,
    gust_ned_m_s: &mut Vector3<f64>,
    dt_s: f64,
    rng: &mut ChaCha8Rng,
) -> Vector3<f64> {
    let a = (-dt_s / config.gust_time_s).exp();
    let kick = config.gust_std_m_s * (1.0 - a * a).sqrt();
    *gust_ned_m_s = *gust_ned_m_s * a + gaussian3(rng, kick);
    config.mean_ned_m_s + *gust_ned_m_s
}

/// Attitude with a small random rotation applied.
pub fn noisy_attitude(q: &UnitQuaternion<f64>, std_rad: f64, rng: &mut ChaCha8Rng) -> UnitQuaternion<f64> {
    q * UnitQuaternion::from_scaled_axis(gaussian3(rng, std_rad))
}
