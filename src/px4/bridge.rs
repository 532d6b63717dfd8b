//! The transport to PX4's uXRCE-DDS bridge: a DDS participant beside the
//! Micro XRCE-DDS Agent, publishing the takeover's messages on the topics
//! PX4's `dds_topics.yaml` subscribes (`rt/fmu/in/...`, types
//! `px4_msgs::msg::dds_::<Name>_`), bodies from [`cdr::encode`].
//!
//! What goes on the wire differs from [`ToPx4`] in one way: every
//! `timestamp*` field is 0. PX4's client replaces a 0 with its own receive
//! time, and reads any other value as the Agent's UTC clock; the daemon's
//! clock (PX4 time from MAVLink) is neither.
//!
//! The DDS participant ([`Dds`], the `px4-dds` feature) is `rustdds`, pure
//! Rust, best effort / volatile / keep-last 1 as PX4's readers are; no
//! reader is needed (PX4's mode comes over MAVLink).

use super::cdr;
use super::msgs::{ActuatorMotors, OffboardControlMode, Px4Message, VehicleCommand};
use super::offboard::ToPx4;

/// One of the three topics the takeover publishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Px4Topic {
    /// `OffboardControlMode`.
    ControlMode,
    /// `ActuatorMotors`.
    Motors,
    /// `VehicleCommand`.
    Command,
}

impl Px4Topic {
    /// All three, in [`Px4Topic::index`] order.
    pub const ALL: [Px4Topic; 3] = [Px4Topic::ControlMode, Px4Topic::Motors, Px4Topic::Command];

    /// Position in [`Px4Topic::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// The DDS topic name (`rt` + PX4's ROS 2 name).
    pub fn dds_name(self) -> String {
        let ros = match self {
            Px4Topic::ControlMode => OffboardControlMode::TOPIC,
            Px4Topic::Motors => ActuatorMotors::TOPIC,
            Px4Topic::Command => VehicleCommand::TOPIC,
        };
        format!("rt{ros}")
    }

    /// The DDS type name PX4's Agent side announces.
    pub fn dds_type(self) -> String {
        let name = match self {
            Px4Topic::ControlMode => OffboardControlMode::NAME,
            Px4Topic::Motors => ActuatorMotors::NAME,
            Px4Topic::Command => VehicleCommand::NAME,
        };
        format!("px4_msgs::msg::dds_::{name}_")
    }
}

/// `message` as it goes on the wire: its topic and CDR body, timestamps 0.
pub fn wire(message: &ToPx4) -> (Px4Topic, Vec<u8>) {
    match *message {
        ToPx4::ControlMode(m) => (
            Px4Topic::ControlMode,
            cdr::encode(&OffboardControlMode { timestamp_us: 0, ..m }),
        ),
        ToPx4::Motors(m) => (
            Px4Topic::Motors,
            cdr::encode(&ActuatorMotors {
                timestamp_us: 0,
                timestamp_sample_us: 0,
                ..m
            }),
        ),
        ToPx4::Command(m) => (
            Px4Topic::Command,
            cdr::encode(&VehicleCommand { timestamp_us: 0, ..m }),
        ),
    }
}

/// Where the takeover's messages go.
pub trait Px4Bridge: Send + std::fmt::Debug {
    /// Publish `message` now.
    fn send(&mut self, message: &ToPx4) -> std::io::Result<()>;
}

#[cfg(feature = "px4-dds")]
pub use dds::Dds;

#[cfg(feature = "px4-dds")]
mod dds {
    use rustdds::no_key::{DataWriter, SerializerAdapter};
    use rustdds::policy::{Durability, History, Reliability};
    use rustdds::{DomainParticipant, QosPolicyBuilder, RepresentationIdentifier, TopicKind};

    use super::{wire, Px4Bridge, Px4Topic, ToPx4};

    /// A CDR body already encoded ([`super::cdr::encode`]).
    #[derive(Debug)]
    pub struct Body(Vec<u8>);

    /// Writes a [`Body`] as it is, under the CDR_LE encapsulation.
    #[derive(Debug)]
    pub struct AsEncoded;

    impl SerializerAdapter<Body> for AsEncoded {
        type Error = std::convert::Infallible;

        fn output_encoding() -> RepresentationIdentifier {
            RepresentationIdentifier::CDR_LE
        }

        fn to_bytes(value: &Body) -> Result<bytes::Bytes, Self::Error> {
            Ok(bytes::Bytes::copy_from_slice(&value.0))
        }
    }

    /// The DDS participant that publishes to PX4's bridge.
    pub struct Dds {
        // Declared first, so dropped first: a writer outliving its
        // participant cannot unregister (rustdds warns at every exit).
        writers: Vec<DataWriter<Body, AsEncoded>>,
        // Kept alive: the writers' participant (its discovery threads).
        _participant: DomainParticipant,
    }

    impl std::fmt::Debug for Dds {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.debug_struct("Dds")
                .field("writers", &self.writers.len())
                .finish()
        }
    }

    fn other(e: impl std::fmt::Display) -> std::io::Error {
        std::io::Error::other(e.to_string())
    }

    impl Dds {
        /// A participant in DDS `domain` (PX4's `UXRCE_DDS_DOM_ID`, 0 by
        /// default) with a writer on each topic.
        pub fn new(domain: u16) -> std::io::Result<Dds> {
            let participant = DomainParticipant::new(domain).map_err(other)?;
            let qos = QosPolicyBuilder::new()
                .reliability(Reliability::BestEffort)
                .durability(Durability::Volatile)
                .history(History::KeepLast { depth: 1 })
                .build();
            let publisher = participant.create_publisher(&qos).map_err(other)?;
            let mut writers = Vec::new();
            for topic in Px4Topic::ALL {
                let t = participant
                    .create_topic(topic.dds_name(), topic.dds_type(), &qos, TopicKind::NoKey)
                    .map_err(other)?;
                writers.push(publisher.create_datawriter_no_key(&t, None).map_err(other)?);
            }
            Ok(Dds {
                writers,
                _participant: participant,
            })
        }
    }

    impl Px4Bridge for Dds {
        fn send(&mut self, message: &ToPx4) -> std::io::Result<()> {
            let (topic, body) = wire(message);
            self.writers[topic.index()].write(Body(body), None).map_err(other)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::px4::motor_map::MotorMap;
    use crate::px4::offboard::Px4Takeover;

    #[test]
    fn the_wire_carries_px4s_names_and_no_timestamps() {
        assert_eq!(Px4Topic::Motors.dds_name(), "rt/fmu/in/actuator_motors");
        assert_eq!(
            Px4Topic::ControlMode.dds_type(),
            "px4_msgs::msg::dds_::OffboardControlMode_"
        );
        assert_eq!(Px4Topic::Command.dds_name(), "rt/fmu/in/vehicle_command");
        let mut t = Px4Takeover::new(MotorMap::QUAD_X, (1, 1), (1, 191));
        let mut out = Vec::new();
        t.tick(123_456_789, Some(&[0.5; 4]), &mut out);
        let topics: Vec<Px4Topic> = out.iter().map(|m| wire(m).0).collect();
        assert_eq!(
            topics,
            [Px4Topic::Command, Px4Topic::ControlMode, Px4Topic::Motors]
        );
        for m in &out {
            let (topic, body) = wire(m);
            assert_eq!(body[..8], [0; 8], "{topic:?}: timestamp 0, PX4 stamps it");
        }
        let (_, motors) = wire(&out[2]);
        assert_eq!(motors[8..16], [0; 8], "timestamp_sample 0 too");
        assert_eq!(motors[20..24], 0.5f32.to_le_bytes());
    }
}
