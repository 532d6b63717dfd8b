//! The SITL truth log: one CSV row per physics step (or per call), with the
//! columns DESIGN.md fixes, so anyone can check the physics from outside
//! (Newton–Euler from the recorded thrusts).
//!
//! Columns: `t_s, x_m, y_m, z_m, vx_m_s, vy_m_s, vz_m_s, qw, qx, qy, qz,
//! p_rad_s, q_rad_s, r_rad_s, thrust_m1_n … thrust_m4_n, cmd_m1 … cmd_m4,
//! health_mask, source`.
//!
//! [`read`] parses a log back (by column name, so added columns do not
//! break readers), for plots and tests.

use std::io::{self, BufRead, Write};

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

/// One row of a truth log, read back.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthRow {
    /// Vehicle time (s).
    pub t_s: f64,
    /// Position NED (m).
    pub position_ned_m: [f64; 3],
    /// Velocity NED (m/s).
    pub velocity_ned_m_s: [f64; 3],
    /// Body rates p, q, r (rad/s).
    pub rate_body_rad_s: [f64; 3],
    /// Thrust produced by M1..M4 (N).
    pub thrust_n: [f64; MOTOR_COUNT],
    /// Normalized command of M1..M4.
    pub command: [f64; MOTOR_COUNT],
    /// Working motors (bit i = motor i+1).
    pub health_mask: u8,
    /// Who commanded the motors.
    pub source: CommandSource,
}

/// A truth log that cannot be read back.
#[derive(Debug, thiserror::Error)]
pub enum TruthLogError {
    /// Reading failed.
    #[error("truth log: {0}")]
    Io(#[from] io::Error),
    /// The header lacks a column.
    #[error("truth log: no column `{0}` in the header")]
    MissingColumn(&'static str),
    /// A row does not parse.
    #[error("truth log line {line}: {what}")]
    Row {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        what: String,
    },
}

/// Read a truth log written by [`TruthLog`].
pub fn read(input: impl BufRead) -> Result<Vec<TruthRow>, TruthLogError> {
    let mut lines = input.lines();
    let header = lines.next().transpose()?.unwrap_or_default();
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let col = |name: &'static str| {
        names
            .iter()
            .position(|h| *h == name)
            .ok_or(TruthLogError::MissingColumn(name))
    };
    let three = |a, b, c| -> Result<[usize; 3], TruthLogError> { Ok([col(a)?, col(b)?, col(c)?]) };
    let t = col("t_s")?;
    let position = three("x_m", "y_m", "z_m")?;
    let velocity = three("vx_m_s", "vy_m_s", "vz_m_s")?;
    let rate = three("p_rad_s", "q_rad_s", "r_rad_s")?;
    let thrust = [
        col("thrust_m1_n")?,
        col("thrust_m2_n")?,
        col("thrust_m3_n")?,
        col("thrust_m4_n")?,
    ];
    let command = [col("cmd_m1")?, col("cmd_m2")?, col("cmd_m3")?, col("cmd_m4")?];
    let (health, source) = (col("health_mask")?, col("source")?);
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let n = i + 2;
        let fields: Vec<&str> = line.split(',').collect();
        let field = |c: usize| {
            fields.get(c).copied().ok_or_else(|| TruthLogError::Row {
                line: n,
                what: format!("{} fields, expected {}", fields.len(), names.len()),
            })
        };
        let num = |c: usize| -> Result<f64, TruthLogError> {
            let f = field(c)?;
            f.parse::<f64>().map_err(|_| TruthLogError::Row {
                line: n,
                what: format!("`{f}` in column `{}` is not a number", names[c]),
            })
        };
        let nums = |cs: [usize; 3]| -> Result<[f64; 3], TruthLogError> {
            Ok([num(cs[0])?, num(cs[1])?, num(cs[2])?])
        };
        let four = |cs: [usize; 4]| -> Result<[f64; 4], TruthLogError> {
            Ok([num(cs[0])?, num(cs[1])?, num(cs[2])?, num(cs[3])?])
        };
        let mask = field(health)?;
        let health_mask = mask.parse::<u8>().map_err(|_| TruthLogError::Row {
            line: n,
            what: format!("health mask `{mask}` is not 0..15"),
        })?;
        let source = match field(source)? {
            "fc" => CommandSource::Fc,
            "override" => CommandSource::Override,
            other => {
                return Err(TruthLogError::Row {
                    line: n,
                    what: format!("source `{other}`: expected fc or override"),
                })
            }
        };
        rows.push(TruthRow {
            t_s: num(t)?,
            position_ned_m: nums(position)?,
            velocity_ned_m_s: nums(velocity)?,
            rate_body_rad_s: nums(rate)?,
            thrust_n: four(thrust)?,
            command: four(command)?,
            health_mask,
            source,
        });
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Failure, SimConfig};
    use propguard_core::motors::Motor;
    use propguard_core::Airframe;

    #[test]
    fn a_log_reads_back_row_for_row() {
        let mut config = SimConfig::new(Airframe::paper());
        config.failures = vec![Failure {
            t_s: 0.05,
            motor: Motor::M2,
            thrust_scale: 0.0,
        }];
        let mut sim = Sim::new(config).unwrap();
        let mut log = TruthLog::new(Vec::new()).unwrap();
        for _ in 0..40 {
            sim.physics_step(&[0.6; MOTOR_COUNT]);
            log.record(&sim, CommandSource::Override).unwrap();
        }
        let bytes = log.finish().unwrap();
        let rows = read(&bytes[..]).unwrap();
        assert_eq!(rows.len(), 40);
        let last = rows.last().unwrap();
        assert!((last.t_s - sim.time_s()).abs() < 1e-4);
        assert_eq!(last.position_ned_m[2], sim.state().position_ned_m.z);
        assert_eq!(last.health_mask, 0b1101);
        assert_eq!(last.source, CommandSource::Override);
        assert_eq!(rows[0].health_mask, 0b1111);
    }

    #[test]
    fn bad_logs_name_the_line_and_the_column() {
        let err = |text: &str| read(text.as_bytes()).unwrap_err().to_string();
        assert!(
            err("t_s,x_m\n").contains("no column `y_m`"),
            "{}",
            err("t_s,x_m\n")
        );
        let good = format!("{HEADER}\n0.0000,0,0,0,0,0,0,1,0,0,0,0,0,0,0,0,0,0,0,0,0,0,15,fc\n");
        assert_eq!(read(good.as_bytes()).unwrap().len(), 1);
        let bad = good.replace("\n0.0000,", "\nsoon,");
        assert!(
            err(&bad).contains("line 2: `soon` in column `t_s`"),
            "{}",
            err(&bad)
        );
        let short = format!("{HEADER}\n0.0,1,2\n");
        assert!(err(&short).contains("line 2"), "{}", err(&short));
        let source = good.replace("15,fc", "15,pilot");
        assert!(err(&source).contains("source `pilot`"), "{}", err(&source));
    }
}
