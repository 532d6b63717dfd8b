//! The vehicle envelope: how far a real vehicle may differ from the preset
//! the decision core believes (DESIGN.md, "Evaluation protocol").
//!
//! [`Envelope::DESIGN`] is the envelope every evaluation and the randomized
//! training draw from: mass ±20 %, each principal inertia ±25 %, motor
//! maximum thrust −20…+10 % (battery sag), motor time constant 20–60 ms, yaw
//! moment coefficient ±25 %, per-motor thrust mismatch ±5 %, rotor inertia
//! ±30 %, centre-of-mass offset up to 1 cm, command latency 0–20 ms. An
//! airframe TOML may narrow or widen it in an `[envelope]` table; a field
//! it leaves out keeps the design value.
//!
//! [`Envelope::draw`] turns uniform numbers into one vehicle. It takes the
//! random source as a closure so that this crate needs no random-number
//! crate and a draw is a pure function of the numbers it is given. The
//! principal inertias of a rigid body obey the triangle inequality
//! (Ixx + Iyy ≥ Izz, …); draws that break it are redrawn, so the envelope
//! is sampled uniformly over its physically possible part.

use serde::{Deserialize, Serialize};

use crate::airframe::{Airframe, AirframeError};
use crate::motors::MOTOR_COUNT;

/// A closed interval `[lo, hi]`.
pub type Interval = [f64; 2];

/// How far a vehicle may differ from its preset. Scales multiply the
/// preset's value; the time constant and the latency are absolute.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Envelope {
    /// Mass scale.
    pub mass_scale: Interval,
    /// Scale of each principal inertia, drawn independently per axis.
    pub inertia_scale: Interval,
    /// Scale of every motor's maximum thrust together (battery sag, props).
    pub max_thrust_scale: Interval,
    /// Motor time constant (s).
    pub motor_time_constant_s: Interval,
    /// Yaw moment coefficient scale.
    pub yaw_moment_scale: Interval,
    /// Largest per-motor thrust mismatch: each motor's thrust is scaled by
    /// a factor drawn from `[1 − this, 1 + this]`.
    pub motor_mismatch: f64,
    /// Rotor inertia scale.
    pub rotor_inertia_scale: Interval,
    /// Largest centre-of-mass offset in the rotor plane (m), drawn uniformly over the disc.
    pub center_of_mass_offset_max_m: f64,
    /// Command latency (s): from the decision to the motors.
    pub command_latency_s: Interval,
}

impl Default for Envelope {
    fn default() -> Self {
        Envelope::DESIGN
    }
}

/// What one vehicle drawn from an envelope differs by.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct VehicleDraw {
    /// Mass scale.
    pub mass_scale: f64,
    /// Principal inertia scales, x, y, z.
    pub inertia_scale: [f64; 3],
    /// Maximum thrust scale (all motors).
    pub max_thrust_scale: f64,
    /// Motor time constant (s).
    pub motor_time_constant_s: f64,
    /// Yaw moment coefficient scale.
    pub yaw_moment_scale: f64,
    /// Each motor's own thrust scale.
    pub motor_thrust_scale: [f64; MOTOR_COUNT],
    /// Rotor inertia scale.
    pub rotor_inertia_scale: f64,
    /// Centre-of-mass offset, body forward and right (m).
    pub center_of_mass_offset_m: [f64; 2],
    /// Command latency (s).
    pub command_latency_s: f64,
}

/// Names of [`VehicleDraw::parameters`], in order.
pub const PARAMETER_NAMES: [&str; 11] = [
    "mass_scale",
    "inertia_x_scale",
    "inertia_y_scale",
    "inertia_z_scale",
    "max_thrust_scale",
    "motor_time_constant_s",
    "yaw_moment_scale",
    "motor_mismatch",
    "rotor_inertia_scale",
    "center_of_mass_offset_m",
    "command_latency_s",
];

/// Tries before [`Envelope::draw`] gives up on a physically possible vehicle.
const MAX_DRAWS: usize = 1000;

/// An envelope that cannot be drawn from.
#[derive(Debug, thiserror::Error)]
pub enum EnvelopeError {
    /// A field is not a valid interval or bound.
    #[error("envelope field `{field}` = {value:?}: {reason}")]
    Invalid {
        /// TOML field name.
        field: &'static str,
        /// The rejected value.
        value: Vec<f64>,
        /// What a valid value looks like.
        reason: &'static str,
    },
    /// No draw gave a vehicle that is physically possible and can lift itself.
    #[error("no vehicle drawn from the envelope in {MAX_DRAWS} tries is valid: {0}")]
    NoValidVehicle(AirframeError),
}

impl Envelope {
    /// The envelope of DESIGN.md.
    pub const DESIGN: Envelope = Envelope {
        mass_scale: [0.8, 1.2],
        inertia_scale: [0.75, 1.25],
        max_thrust_scale: [0.8, 1.1],
        motor_time_constant_s: [0.02, 0.06],
        yaw_moment_scale: [0.75, 1.25],
        motor_mismatch: 0.05,
        rotor_inertia_scale: [0.7, 1.3],
        center_of_mass_offset_max_m: 0.01,
        command_latency_s: [0.0, 0.02],
    };

    /// Check every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), EnvelopeError> {
        fn interval(field: &'static str, v: Interval, min: f64, strict: bool) -> Result<(), EnvelopeError> {
            let [lo, hi] = v;
            let above = if strict { lo > min } else { lo >= min };
            if lo.is_finite() && hi.is_finite() && above && lo <= hi {
                Ok(())
            } else {
                Err(EnvelopeError::Invalid {
                    field,
                    value: v.to_vec(),
                    reason: if strict {
                        "must be [lo, hi] with 0 < lo ≤ hi, finite"
                    } else {
                        "must be [lo, hi] with 0 ≤ lo ≤ hi, finite"
                    },
                })
            }
        }
        fn bound(field: &'static str, v: f64, max: f64) -> Result<(), EnvelopeError> {
            if v.is_finite() && (0.0..max).contains(&v) {
                Ok(())
            } else {
                Err(EnvelopeError::Invalid {
                    field,
                    value: vec![v],
                    reason: "must be finite, ≥ 0 and below its physical limit (mismatch < 1, offset < 1 m)",
                })
            }
        }
        interval("mass_scale", self.mass_scale, 0.0, true)?;
        interval("inertia_scale", self.inertia_scale, 0.0, true)?;
        interval("max_thrust_scale", self.max_thrust_scale, 0.0, true)?;
        interval("motor_time_constant_s", self.motor_time_constant_s, 0.0, true)?;
        interval("yaw_moment_scale", self.yaw_moment_scale, 0.0, true)?;
        bound("motor_mismatch", self.motor_mismatch, 1.0)?;
        interval("rotor_inertia_scale", self.rotor_inertia_scale, 0.0, false)?;
        bound(
            "center_of_mass_offset_max_m",
            self.center_of_mass_offset_max_m,
            1.0,
        )?;
        interval("command_latency_s", self.command_latency_s, 0.0, false)?;
        Ok(())
    }

    /// The range of the parameter `PARAMETER_NAMES[i]` over this envelope.
    pub fn parameter_range(&self, i: usize) -> Interval {
        let m = self.motor_mismatch;
        match PARAMETER_NAMES[i] {
            "mass_scale" => self.mass_scale,
            "inertia_x_scale" | "inertia_y_scale" | "inertia_z_scale" => self.inertia_scale,
            "max_thrust_scale" => self.max_thrust_scale,
            "motor_time_constant_s" => self.motor_time_constant_s,
            "yaw_moment_scale" => self.yaw_moment_scale,
            "motor_mismatch" => [0.0, m],
            "rotor_inertia_scale" => self.rotor_inertia_scale,
            "center_of_mass_offset_m" => [0.0, self.center_of_mass_offset_max_m],
            _ => self.command_latency_s,
        }
    }

    /// One vehicle: `nominal` changed by a draw from this envelope.
    /// `uniform` returns numbers uniform in [0, 1).
    pub fn draw(
        &self,
        nominal: &Airframe,
        uniform: &mut impl FnMut() -> f64,
    ) -> Result<(Airframe, VehicleDraw), EnvelopeError> {
        self.validate()?;
        for _ in 1..MAX_DRAWS {
            let draw = self.draw_once(uniform);
            let airframe = draw.apply(nominal);
            if airframe.validate().is_ok() {
                return Ok((airframe, draw));
            }
        }
        let draw = self.draw_once(uniform);
        let airframe = draw.apply(nominal);
        airframe.validate().map_err(EnvelopeError::NoValidVehicle)?;
        Ok((airframe, draw))
    }

    fn draw_once(&self, u: &mut impl FnMut() -> f64) -> VehicleDraw {
        let mut pick = |[lo, hi]: Interval| lo + (hi - lo) * u();
        let mass_scale = pick(self.mass_scale);
        let inertia_scale = [(); 3].map(|_| pick(self.inertia_scale));
        let max_thrust_scale = pick(self.max_thrust_scale);
        let motor_time_constant_s = pick(self.motor_time_constant_s);
        let yaw_moment_scale = pick(self.yaw_moment_scale);
        let m = self.motor_mismatch;
        let motor_thrust_scale = [(); MOTOR_COUNT].map(|_| pick([1.0 - m, 1.0 + m]));
        let rotor_inertia_scale = pick(self.rotor_inertia_scale);
        let radius_m = self.center_of_mass_offset_max_m * pick([0.0, 1.0]).sqrt();
        let angle = pick([0.0, std::f64::consts::TAU]);
        let command_latency_s = pick(self.command_latency_s);
        VehicleDraw {
            mass_scale,
            inertia_scale,
            max_thrust_scale,
            motor_time_constant_s,
            yaw_moment_scale,
            motor_thrust_scale,
            rotor_inertia_scale,
            center_of_mass_offset_m: [radius_m * angle.cos(), radius_m * angle.sin()],
            command_latency_s,
        }
    }
}

impl VehicleDraw {
    /// The draw that changes nothing.
    pub const NOMINAL: VehicleDraw = VehicleDraw {
        mass_scale: 1.0,
        inertia_scale: [1.0; 3],
        max_thrust_scale: 1.0,
        motor_time_constant_s: f64::NAN,
        yaw_moment_scale: 1.0,
        motor_thrust_scale: [1.0; MOTOR_COUNT],
        rotor_inertia_scale: 1.0,
        center_of_mass_offset_m: [0.0; 2],
        command_latency_s: 0.0,
    };

    /// `nominal` changed by this draw (its own mismatch, offset and latency
    /// are replaced, its name gets a `+envelope` suffix).
    pub fn apply(&self, nominal: &Airframe) -> Airframe {
        let mut a = nominal.clone();
        a.name = format!("{}+envelope", nominal.name);
        a.mass_kg *= self.mass_scale;
        for (i, s) in a.inertia_kg_m2.iter_mut().zip(self.inertia_scale) {
            *i *= s;
        }
        a.motor_max_thrust_n *= self.max_thrust_scale;
        if self.motor_time_constant_s.is_finite() {
            a.motor_time_constant_s = self.motor_time_constant_s;
        }
        a.yaw_moment_coefficient_m *= self.yaw_moment_scale;
        a.motor_thrust_scale = self.motor_thrust_scale;
        a.rotor_inertia_kg_m2 *= self.rotor_inertia_scale;
        a.center_of_mass_offset_m = self.center_of_mass_offset_m;
        a.command_latency_s = self.command_latency_s;
        a
    }

    /// The draw of `airframe` relative to `nominal` (for a vehicle read
    /// from a file: what its parameters are in the envelope's terms).
    pub fn between(nominal: &Airframe, airframe: &Airframe) -> VehicleDraw {
        let r = |a: f64, b: f64| if b > 0.0 { a / b } else { f64::NAN };
        VehicleDraw {
            mass_scale: r(airframe.mass_kg, nominal.mass_kg),
            inertia_scale: std::array::from_fn(|i| r(airframe.inertia_kg_m2[i], nominal.inertia_kg_m2[i])),
            max_thrust_scale: r(airframe.motor_max_thrust_n, nominal.motor_max_thrust_n),
            motor_time_constant_s: airframe.motor_time_constant_s,
            yaw_moment_scale: r(
                airframe.yaw_moment_coefficient_m,
                nominal.yaw_moment_coefficient_m,
            ),
            motor_thrust_scale: airframe.motor_thrust_scale,
            rotor_inertia_scale: r(airframe.rotor_inertia_kg_m2, nominal.rotor_inertia_kg_m2),
            center_of_mass_offset_m: airframe.center_of_mass_offset_m,
            command_latency_s: airframe.command_latency_s,
        }
    }

    /// The values named by [`PARAMETER_NAMES`], in order: the per-motor
    /// mismatch as its largest |scale − 1|, the offset as its length.
    pub fn parameters(&self) -> [f64; PARAMETER_NAMES.len()] {
        let mismatch = self
            .motor_thrust_scale
            .iter()
            .fold(0.0_f64, |m, s| m.max((s - 1.0).abs()));
        let [ox, oy] = self.center_of_mass_offset_m;
        [
            self.mass_scale,
            self.inertia_scale[0],
            self.inertia_scale[1],
            self.inertia_scale[2],
            self.max_thrust_scale,
            self.motor_time_constant_s,
            self.yaw_moment_scale,
            mismatch,
            self.rotor_inertia_scale,
            ox.hypot(oy),
            self.command_latency_s,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A reproducible uniform source (SplitMix64).
    fn uniform(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed;
        move || {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    #[test]
    fn draws_stay_inside_the_design_envelope_and_cover_it() {
        let nominal = Airframe::paper();
        let e = Envelope::DESIGN;
        let mut u = uniform(7);
        let mut lo = [f64::INFINITY; PARAMETER_NAMES.len()];
        let mut hi = [f64::NEG_INFINITY; PARAMETER_NAMES.len()];
        for _ in 0..2000 {
            let (a, d) = e.draw(&nominal, &mut u).unwrap();
            a.validate().unwrap();
            let [ixx, iyy, izz] = a.inertia_kg_m2;
            assert!(ixx + iyy >= izz);
            assert_eq!(
                VehicleDraw::between(&nominal, &a)
                    .parameters()
                    .map(|v| (v * 1e9).round()),
                d.parameters().map(|v| (v * 1e9).round())
            );
            for (i, v) in d.parameters().into_iter().enumerate() {
                let [l, h] = e.parameter_range(i);
                assert!(
                    v >= l - 1e-12 && v <= h + 1e-12,
                    "{} = {v} outside [{l}, {h}]",
                    PARAMETER_NAMES[i]
                );
                lo[i] = lo[i].min(v);
                hi[i] = hi[i].max(v);
            }
        }
        // Every parameter spans most of its range (a sampler stuck at the
        // nominal value, or one that ignores a field, fails here).
        for i in 0..PARAMETER_NAMES.len() {
            let [l, h] = e.parameter_range(i);
            assert!(
                hi[i] - lo[i] > 0.8 * (h - l),
                "{}: drew only [{}, {}]",
                PARAMETER_NAMES[i],
                lo[i],
                hi[i]
            );
        }
    }

    #[test]
    fn a_draw_is_a_function_of_its_numbers() {
        let nominal = Airframe::paper();
        let a = Envelope::DESIGN.draw(&nominal, &mut uniform(3)).unwrap();
        let b = Envelope::DESIGN.draw(&nominal, &mut uniform(3)).unwrap();
        let c = Envelope::DESIGN.draw(&nominal, &mut uniform(4)).unwrap();
        assert_eq!(a, b);
        assert_ne!(a.0, c.0);
    }

    #[test]
    fn a_point_envelope_is_the_nominal_vehicle_with_its_offsets() {
        let nominal = Airframe::paper();
        let e = Envelope {
            mass_scale: [1.2, 1.2],
            inertia_scale: [1.0, 1.0],
            max_thrust_scale: [1.0, 1.0],
            motor_time_constant_s: [0.05, 0.05],
            yaw_moment_scale: [1.0, 1.0],
            motor_mismatch: 0.0,
            rotor_inertia_scale: [1.0, 1.0],
            center_of_mass_offset_max_m: 0.0,
            command_latency_s: [0.01, 0.01],
        };
        let (a, _) = e.draw(&nominal, &mut uniform(1)).unwrap();
        assert!((a.mass_kg - 0.48).abs() < 1e-12);
        assert_eq!(a.inertia_kg_m2, nominal.inertia_kg_m2);
        assert_eq!(a.motor_time_constant_s, 0.05);
        assert_eq!(a.command_latency_s, 0.01);
        assert_eq!(a.motor_thrust_scale, [1.0; MOTOR_COUNT]);
    }

    #[test]
    fn bad_envelopes_name_their_field() {
        let mut e = Envelope::DESIGN;
        e.mass_scale = [1.2, 0.8];
        let err = e.validate().unwrap_err().to_string();
        assert!(err.contains("mass_scale"), "{err}");
        let mut e = Envelope::DESIGN;
        e.motor_mismatch = 1.5;
        assert!(e.validate().unwrap_err().to_string().contains("motor_mismatch"));
        let mut e = Envelope::DESIGN;
        e.command_latency_s = [f64::NAN, 0.0];
        assert!(e
            .validate()
            .unwrap_err()
            .to_string()
            .contains("command_latency_s"));
        // A vehicle that can never lift itself is refused, not looped on.
        let mut e = Envelope::DESIGN;
        e.max_thrust_scale = [0.01, 0.01];
        assert!(matches!(
            e.draw(&Airframe::paper(), &mut uniform(1)),
            Err(EnvelopeError::NoValidVehicle(_))
        ));
    }
}
