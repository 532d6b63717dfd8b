//! The SITL truth log: one CSV row per physics step (or per call), with the
//! columns DESIGN.md fixes, so anyone can check the physics from outside
//! (Newton–Euler from the recorded thrusts).
//!
//! Columns: `t_s, x_m, y_m, z_m, vx_m_s, vy_m_s, vz_m_s, qw, qx, qy, qz,
//! p_rad_s, q_rad_s, r_rad_s, thrust_m1_n … thrust_m4_n, cmd_m1 … cmd_m4,
//! health_mask, source`.

use std::io::{self, Write};

use propguard_core::motors::MOTOR_COUNT;

use crate::Sim;

/// The header line.
pub const HEADER: &str = "t_s,x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s,qw,qx,qy,qz,p_rad_s,q_rad_s,r_rad_s,\
thrust_m1_n,thrust_m2_n,thrust_m3_n,thrust_m4_n,cmd_m1,cmd_m2,cmd_m3,cmd_m4,health_mask,source";

/// Who commanded the motors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandSource {
    /// The built-in flight controller.
    Fc,
    /// An actuator override (the daemon).
    Override,
}

impl CommandSource {
    /// The value of the `source` column.
    pub fn as_str(self) -> &'static str {
        match self {
            CommandSource::Fc => "fc",
            CommandSource::Override => "override",
        }
    }
}

/// Writes truth rows to any writer (a buffered file in practice).
#[derive(Debug)]
pub struct TruthLog<W: Write> {
    out: W,
}

impl<W: Write> TruthLog<W> {
    /// Start a log: writes the header line.
    pub fn new(mut out: W) -> io::Result<TruthLog<W>> {
        writeln!(out, "{HEADER}")?;
        Ok(TruthLog { out })
    }

    /// Append the state of `sim` now.
    pub fn record(&mut self, sim: &Sim, source: CommandSource) -> io::Result<()> {
        let s = sim.state();
        let q = s.attitude.quaternion();
        let thrust = sim.produced_thrust_n();
        let cmd = sim.last_command();
        write!(
            self.out,
            "{:.4},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            sim.time_s(),
            s.position_ned_m.x,
            s.position_ned_m.y,
            s.position_ned_m.z,
            s.velocity_ned_m_s.x,
            s.velocity_ned_m_s.y,
            s.velocity_ned_m_s.z,
            q.w,
            q.i,
            q.j,
            q.k,
            s.rate_body_rad_s.x,
            s.rate_body_rad_s.y,
            s.rate_body_rad_s.z
        )?;
        for v in thrust.iter().chain(cmd.iter()).take(2 * MOTOR_COUNT) {
            write!(self.out, ",{v}")?;
        }
        writeln!(self.out, ",{},{}", sim.health().mask(), source.as_str())
    }

    /// Flush and hand back the writer.
    pub fn finish(mut self) -> io::Result<W> {
        self.out.flush()?;
        Ok(self.out)
    }
}
