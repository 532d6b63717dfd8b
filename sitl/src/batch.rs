//! Many vehicles stepped together for training: structure-of-arrays state,
//! split over all cores with rayon.
//!
//! Each vehicle's control period is the same [`crate::sim`] code as the
//! single-vehicle [`crate::Sim`] (the state is gathered from the arrays into
//! a [`BodyState`], stepped, and scattered back), so vehicle `i` of a batch
//! equals a `Sim` seeded with [`BatchSim::vehicle_seed`]`(seed, i)` bit for bit.
//! Each vehicle draws from its own random streams, so results do not depend
//! on how the batch is split over threads.

use nalgebra::{UnitQuaternion, Vector3};
use propguard_core::motors::{MotorHealth, MOTOR_COUNT};
use rayon::prelude::*;

use crate::failure::Failure;
use crate::physics::{BodyState, Contact};
use crate::sim::{advance, measure, Extras, Measurement, Shared, SimConfig, SimError};

/// Vehicles per rayon task: big enough that scheduling costs nothing.
const MIN_VEHICLES_PER_TASK: usize = 64;

/// A batch of vehicles with the same rates; each vehicle's airframe is the
/// batch's unless [`BatchSim::set_airframe`] gives it its own.
#[derive(Debug, Clone)]
pub struct BatchSim {
    shared: Shared,
    seed: u64,
    steps: u64,
    /// Position NED (m) per vehicle.
    pub position_ned_m: Vec<Vector3<f64>>,
    /// Velocity NED (m/s) per vehicle.
    pub velocity_ned_m_s: Vec<Vector3<f64>>,
    /// Attitude body → world per vehicle.
    pub attitude: Vec<UnitQuaternion<f64>>,
    /// Body rate FRD (rad/s) per vehicle.
    pub rate_body_rad_s: Vec<Vector3<f64>>,
    /// Lagged motor thrust (N) per vehicle.
    pub motor_thrust_n: Vec<[f64; MOTOR_COUNT]>,
    /// Ground contact per vehicle.
    pub contact: Vec<Contact>,
    extras: Vec<Extras>,
}

impl BatchSim {
    /// The seed of vehicle `index` in a batch seeded with `seed`.
    pub fn vehicle_seed(seed: u64, index: usize) -> u64 {
        // SplitMix64 of (seed, index): well-spread, cheap, reproducible.
        let mut z = seed ^ (index as u64).wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// `count` vehicles resting on the ground at the origin. `config.failures` applies to every vehicle.
    pub fn new(config: &SimConfig, count: usize) -> Result<BatchSim, SimError> {
        let shared = Shared::new(config)?;
        let body = BodyState::on_ground();
        let extras = (0..count)
            .map(|i| {
                Extras::new(
                    &shared,
                    Self::vehicle_seed(config.seed, i),
                    config.failures.clone(),
                )
            })
            .collect();
        Ok(BatchSim {
            shared,
            seed: config.seed,
            steps: 0,
            position_ned_m: vec![body.position_ned_m; count],
            velocity_ned_m_s: vec![body.velocity_ned_m_s; count],
            attitude: vec![body.attitude; count],
            rate_body_rad_s: vec![body.rate_body_rad_s; count],
            motor_thrust_n: vec![body.motor_thrust_n; count],
            contact: vec![Contact::Landed; count],
            extras,
        })
    }

    /// Number of vehicles.
    pub fn len(&self) -> usize {
        self.contact.len()
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.contact.is_empty()
    }

    /// The state of vehicle `i`.
    pub fn body(&self, i: usize) -> BodyState {
        BodyState {
            position_ned_m: self.position_ned_m[i],
            velocity_ned_m_s: self.velocity_ned_m_s[i],
            attitude: self.attitude[i],
            rate_body_rad_s: self.rate_body_rad_s[i],
            motor_thrust_n: self.motor_thrust_n[i],
        }
    }

    /// Put vehicle `i` in `body`, airborne unless on the ground.
    pub fn set_body(&mut self, i: usize, body: BodyState) {
        self.position_ned_m[i] = body.position_ned_m;
        self.velocity_ned_m_s[i] = body.velocity_ned_m_s;
        self.attitude[i] = body.attitude;
        self.rate_body_rad_s[i] = body.rate_body_rad_s;
        self.motor_thrust_n[i] = body.motor_thrust_n;
        self.contact[i] = if body.position_ned_m.z >= 0.0 {
            Contact::Landed
        } else {
            Contact::Airborne
        };
        self.extras[i].delay = Default::default();
    }

    /// Restart vehicle `i`: new body, fresh random streams, only `failures`
    /// scheduled (relative to the batch clock), all propellers whole.
    pub fn reset_vehicle(&mut self, i: usize, body: BodyState, episode: u64, failures: Vec<Failure>) {
        let seed = Self::vehicle_seed(self.seed ^ episode.wrapping_mul(0xD1B5_4A32_D192_ED03), i);
        let params = std::mem::replace(&mut self.extras[i].params, self.shared.params.clone());
        self.extras[i] = Extras::new(&self.shared, seed, failures);
        self.extras[i].params = params;
        self.set_body(i, body);
    }

    /// Fly vehicle `i` as `airframe` from now on (the batch's rates stay):
    /// for training over a vehicle envelope. A bad airframe is refused.
    pub fn set_airframe(&mut self, i: usize, airframe: &propguard_core::Airframe) -> Result<(), SimError> {
        airframe.validate()?;
        self.extras[i].params = crate::physics::PhysicsParams::new(airframe, self.shared.physics_hz);
        Ok(())
    }

    /// Which motors of vehicle `i` still make thrust.
    pub fn health(&self, i: usize) -> MotorHealth {
        self.extras[i].health()
    }

    /// Batch time (s).
    pub fn time_s(&self) -> f64 {
        self.steps as f64 * self.shared.params.dt_s
    }

    /// Physics step (s).
    pub fn physics_dt_s(&self) -> f64 {
        self.shared.params.dt_s
    }

    /// Physics steps per control period.
    pub fn substeps(&self) -> u32 {
        self.shared.substeps
    }

    /// Advance every vehicle one control period; `commands[i]` drives vehicle `i`.
    ///
    /// # Panics
    /// If `commands.len()` differs from the batch size (a programming error).
    pub fn step(&mut self, commands: &[[f64; MOTOR_COUNT]]) {
        assert_eq!(commands.len(), self.len(), "one command per vehicle");
        let shared = &self.shared;
        let start = self.steps;
        (
            self.position_ned_m.par_iter_mut(),
            self.velocity_ned_m_s.par_iter_mut(),
            self.attitude.par_iter_mut(),
            self.rate_body_rad_s.par_iter_mut(),
            self.motor_thrust_n.par_iter_mut(),
            self.contact.par_iter_mut(),
            self.extras.par_iter_mut(),
            commands.par_iter(),
        )
            .into_par_iter()
            .with_min_len(MIN_VEHICLES_PER_TASK)
            .for_each(|(p, v, q, w, f, contact, extras, command)| {
                let mut body = BodyState {
                    position_ned_m: *p,
                    velocity_ned_m_s: *v,
                    attitude: *q,
                    rate_body_rad_s: *w,
                    motor_thrust_n: *f,
                };
                let mut steps = start;
                advance(shared, &mut body, contact, extras, &mut steps, command);
                (*p, *v, *q, *w, *f) = (
                    body.position_ned_m,
                    body.velocity_ned_m_s,
                    body.attitude,
                    body.rate_body_rad_s,
                    body.motor_thrust_n,
                );
            });
        self.steps += u64::from(shared.substeps);
    }

    /// Sensor readings of vehicle `i` (noisy when configured).
    pub fn measure(&mut self, i: usize) -> Measurement {
        let body = self.body(i);
        let t_s = self.time_s();
        measure(&self.shared, &body, &mut self.extras[i], t_s)
    }
}
