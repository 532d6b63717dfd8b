//! The daemon's PX4 actuator edge, sans I/O: what it must know about a PX4
//! before it may take over (its motor order and its failsafes, read as
//! parameters over MAVLink), and then, tick by tick, the messages for PX4's
//! DDS bridge ([`Px4Takeover`]). The session feeds it PARAM_VALUE and
//! HEARTBEAT and asks it each tick; the bridge sends what it returns.
//!
//! Until every parameter of [`PARAMS`] has arrived the edge cannot command,
//! and a refusal (a motor order it cannot map, a failsafe that would fight
//! the takeover) is final for the connection: the daemon then only detects.

use std::collections::BTreeMap;

use propguard_core::motors::MOTOR_COUNT;

use super::motor_map::{MotorMap, MotorMapError};
use super::offboard::{Px4Takeover, ToPx4};
use super::setup::{self, Px4SetupError};

/// The parameters the edge reads: PX4's control allocation (motor order)
/// and the failsafes [`setup::check`] judges.
pub const PARAMS: [&str; 19] = [
    "CA_AIRFRAME",
    "CA_ROTOR_COUNT",
    "CA_ROTOR0_PX",
    "CA_ROTOR0_PY",
    "CA_ROTOR0_KM",
    "CA_ROTOR1_PX",
    "CA_ROTOR1_PY",
    "CA_ROTOR1_KM",
    "CA_ROTOR2_PX",
    "CA_ROTOR2_PY",
    "CA_ROTOR2_KM",
    "CA_ROTOR3_PX",
    "CA_ROTOR3_PY",
    "CA_ROTOR3_KM",
    "CBRK_FLIGHTTERM",
    "FD_FAIL_R",
    "FD_FAIL_P",
    "FD_ACT_EN",
    "COM_ACT_FAIL_ACT",
];

/// Why the edge will not take over this PX4.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Px4Refusal {
    /// Its parameters have not all arrived yet.
    #[error("PX4's motor order and failsafes are not read yet ({missing} of {} parameters missing)", PARAMS.len())]
    NotRead {
        /// How many are still missing.
        missing: usize,
    },
    /// Its motor order cannot be mapped.
    #[error("PX4's actuator configuration: {0}")]
    MotorMap(#[from] MotorMapError),
    /// Its failsafes would fight the takeover.
    #[error(transparent)]
    Setup(#[from] Px4SetupError),
}

#[derive(Debug, Clone)]
enum State {
    Reading,
    Ready(Box<Px4Takeover>),
    Refused(Px4Refusal),
}

/// What the daemon knows about one PX4 and how it takes it over.
#[derive(Debug, Clone)]
pub struct Px4Edge {
    target: (u8, u8),
    source: (u8, u16),
    params: BTreeMap<String, f32>,
    state: State,
    main_mode: Option<u8>,
}

impl Px4Edge {
    /// The edge for PX4 `target` (system, component), the daemon being `source`.
    pub fn new(target: (u8, u8), source: (u8, u16)) -> Px4Edge {
        Px4Edge {
            target,
            source,
            params: BTreeMap::new(),
            state: State::Reading,
            main_mode: None,
        }
    }

    /// The parameters still to ask for (none once decided).
    pub fn missing_params(&self) -> Vec<&'static str> {
        match self.state {
            State::Reading => PARAMS
                .into_iter()
                .filter(|p| !self.params.contains_key(*p))
                .collect(),
            _ => Vec::new(),
        }
    }

    /// A parameter as PX4 reported it. Returns the decision when this was
    /// the last one missing: the motor map, or why the edge refuses.
    pub fn on_param(&mut self, name: &str, value: f32) -> Option<Result<MotorMap, Px4Refusal>> {
        if !matches!(self.state, State::Reading) || !PARAMS.contains(&name) {
            return None;
        }
        self.params.insert(name.to_string(), value);
        if self.params.len() < PARAMS.len() {
            return None;
        }
        let param = |n: &str| self.params.get(n).copied();
        let decided = MotorMap::from_params(param)
            .map_err(Px4Refusal::from)
            .and_then(|map| setup::check(param).map(|()| map).map_err(Px4Refusal::from));
        self.state = match &decided {
            Ok(map) => {
                let mut takeover = Px4Takeover::new(*map, self.target, self.source);
                if let Some(mode) = self.main_mode {
                    takeover.on_px4_mode(mode);
                }
                State::Ready(Box::new(takeover))
            }
            Err(e) => State::Refused(e.clone()),
        };
        Some(decided)
    }

    /// PX4's HEARTBEAT `custom_mode`: its main mode is bits 16–23.
    pub fn on_heartbeat(&mut self, custom_mode: u32) {
        let mode = ((custom_mode >> 16) & 0xFF) as u8;
        self.main_mode = Some(mode);
        if let State::Ready(t) = &mut self.state {
            t.on_px4_mode(mode);
        }
    }

    /// Whether PX4 says it is in offboard mode (false until it is known).
    pub fn px4_in_offboard(&self) -> bool {
        match &self.state {
            State::Ready(t) => t.px4_in_offboard(),
            _ => false,
        }
    }

    /// One tick at vehicle time `now_us` with the core's command, if it
    /// flies the vehicle: what to send is appended to `out`. `Ok(false)`: a
    /// command that is not finite or not in [0, 1] (no setpoint sent);
    /// `Err`: the edge cannot command this PX4 (nothing sent).
    pub fn tick(
        &mut self,
        now_us: u64,
        motors: Option<&[f32; MOTOR_COUNT]>,
        out: &mut Vec<ToPx4>,
    ) -> Result<bool, Px4Refusal> {
        match &mut self.state {
            State::Ready(t) => Ok(t.tick(now_us, motors, out)),
            State::Refused(e) if motors.is_some() => Err(e.clone()),
            State::Reading if motors.is_some() => Err(Px4Refusal::NotRead {
                missing: PARAMS.len() - self.params.len(),
            }),
            _ => Ok(true),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::px4::msgs::PX4_CUSTOM_MAIN_MODE_OFFBOARD;

    /// PX4's default Quad-X (SIH `sihsim_quadx`) and its default failsafes.
    fn px4_defaults(name: &str) -> Option<f32> {
        Some(match name {
            "CA_AIRFRAME" | "FD_ACT_EN" | "COM_ACT_FAIL_ACT" => 0.0,
            "CA_ROTOR_COUNT" => 4.0,
            "CA_ROTOR0_PX" | "CA_ROTOR0_PY" | "CA_ROTOR2_PX" | "CA_ROTOR3_PY" => 0.15,
            "CA_ROTOR1_PX" | "CA_ROTOR1_PY" | "CA_ROTOR2_PY" | "CA_ROTOR3_PX" => -0.15,
            "CA_ROTOR0_KM" | "CA_ROTOR1_KM" => 0.05,
            "CA_ROTOR2_KM" | "CA_ROTOR3_KM" => -0.05,
            "CBRK_FLIGHTTERM" => 121_212.0,
            "FD_FAIL_R" | "FD_FAIL_P" => 60.0,
            _ => return None,
        })
    }

    #[test]
    fn it_commands_only_once_every_parameter_is_read_and_follows_the_mode_px4_reports() {
        let mut edge = Px4Edge::new((1, 1), (42, 191));
        let mut out = Vec::new();
        let cmd = [0.5; 4];
        assert_eq!(edge.missing_params().len(), PARAMS.len());
        assert_eq!(
            edge.tick(0, Some(&cmd), &mut out),
            Err(Px4Refusal::NotRead {
                missing: PARAMS.len()
            })
        );
        assert!(out.is_empty());
        edge.on_heartbeat(u32::from(PX4_CUSTOM_MAIN_MODE_OFFBOARD) << 16);
        for name in &PARAMS[..PARAMS.len() - 1] {
            assert_eq!(edge.on_param(name, px4_defaults(name).unwrap()), None);
        }
        assert_eq!(edge.missing_params(), ["COM_ACT_FAIL_ACT"]);
        assert_eq!(
            edge.on_param("SYS_AUTOSTART", 10040.0),
            None,
            "not one of its parameters"
        );
        let last = PARAMS[PARAMS.len() - 1];
        let decided = edge.on_param(last, px4_defaults(last).unwrap());
        assert!(matches!(decided, Some(Ok(_))), "{decided:?}");
        assert!(edge.missing_params().is_empty());
        assert!(edge.px4_in_offboard(), "the mode heard before the map counts");
        assert_eq!(edge.tick(10_000, Some(&cmd), &mut out), Ok(true));
        assert!(out.iter().any(|m| matches!(m, ToPx4::Motors(_))));
        out.clear();
        assert_eq!(edge.tick(120_000, Some(&cmd), &mut out), Ok(true));
        assert!(
            !out.iter().any(|m| matches!(m, ToPx4::Command(_))),
            "in offboard already: the mode command is not repeated"
        );
    }

    #[test]
    fn a_px4_that_would_fight_the_takeover_is_refused_for_good() {
        let mut edge = Px4Edge::new((1, 1), (42, 191));
        for name in PARAMS {
            let value = match name {
                "CBRK_FLIGHTTERM" => 0.0,
                _ => px4_defaults(name).unwrap(),
            };
            if let Some(decided) = edge.on_param(name, value) {
                let err = decided.unwrap_err();
                assert!(err.to_string().contains("CBRK_FLIGHTTERM = 121212"), "{err}");
            }
        }
        let mut out = Vec::new();
        let err = edge.tick(0, Some(&[0.5; 4]), &mut out).unwrap_err();
        assert!(matches!(err, Px4Refusal::Setup(_)), "{err}");
        assert_eq!(edge.tick(0, None, &mut out), Ok(true));
        assert!(out.is_empty(), "no proof of life for a PX4 it will not take over");
        assert_eq!(edge.on_param("CBRK_FLIGHTTERM", 121_212.0), None, "decided once");
    }
}
