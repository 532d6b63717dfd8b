//! The daemon's PX4 messages (`src/px4/msgs.rs`) against PX4's own
//! definitions: the copies in `px4/msg/` always, and those copies against a
//! PX4 source tree when `PX4_DIR` names one (skipped with a message
//! otherwise). A PX4 update that changes a message fails here instead of
//! flying garbage.

use std::path::{Path, PathBuf};

use propguard::px4::msgs::{
    ActuatorMotors, FieldValue, OffboardControlMode, Px4Message, VehicleCommand, ACTUATOR_MOTORS_CONTROLS,
    PX4_CUSTOM_MAIN_MODE_OFFBOARD, VEHICLE_CMD_DO_SET_MODE,
};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A `.msg` file: its fields (type, name) in order and its constants (name, value).
struct Definition {
    fields: Vec<(String, String)>,
    constants: Vec<(String, String)>,
}

fn parse(text: &str) -> Definition {
    let mut d = Definition {
        fields: Vec::new(),
        constants: Vec::new(),
    };
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let (decl, value) = match line.split_once('=') {
            Some((decl, value)) => (decl.trim(), Some(value.trim())),
            None => (line, None),
        };
        let mut words = decl.split_whitespace();
        let (ty, name) = (words.next().unwrap(), words.next().unwrap());
        match value {
            Some(v) => d.constants.push((name.to_string(), v.to_string())),
            None => d.fields.push((ty.to_string(), name.to_string())),
        }
    }
    d
}

fn definition<M: Px4Message>() -> Definition {
    let path = repo().join("px4/msg").join(format!("{}.msg", M::NAME));
    parse(&std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
}

fn constant(d: &Definition, name: &str) -> Option<String> {
    d.constants
        .iter()
        .find(|(n, _)| n == name)
        .map(|(_, v)| v.clone())
}

fn check<M: Px4Message>(sample: &M) {
    let d = definition::<M>();
    let ours: Vec<(String, String)> = sample
        .fields()
        .into_iter()
        .map(|(name, v): (&str, FieldValue)| (v.px4_type(), name.to_string()))
        .collect();
    assert_eq!(
        ours,
        d.fields,
        "{}: fields differ from px4/msg/{}.msg",
        M::NAME,
        M::NAME
    );
    let version = constant(&d, "MESSAGE_VERSION").map_or(0, |v| v.parse().unwrap());
    assert_eq!(M::VERSION, version, "{}: MESSAGE_VERSION", M::NAME);
    let topics = std::fs::read_to_string(repo().join("px4/dds_topics.yaml")).unwrap();
    let listed = topics
        .lines()
        .any(|l| l.trim() == format!("- topic: {}", M::TOPIC));
    assert!(listed, "{} is not in px4/dds_topics.yaml", M::TOPIC);
}

#[test]
fn the_daemons_px4_messages_are_px4s_definitions() {
    check(&OffboardControlMode::default());
    check(&ActuatorMotors {
        timestamp_us: 0,
        timestamp_sample_us: 0,
        reversible_flags: 0,
        control: [0.0; ACTUATOR_MOTORS_CONTROLS],
    });
    check(&VehicleCommand::default());
    let motors = definition::<ActuatorMotors>();
    assert_eq!(
        constant(&motors, "NUM_CONTROLS"),
        Some(ACTUATOR_MOTORS_CONTROLS.to_string())
    );
    let command = definition::<VehicleCommand>();
    assert_eq!(
        constant(&command, "VEHICLE_CMD_DO_SET_MODE"),
        Some(VEHICLE_CMD_DO_SET_MODE.to_string())
    );
    // PX4's offboard main mode (px4_custom_mode.h) is not in a .msg file; the
    // offboard navigation state of VehicleStatus is 14 for it.
    assert_eq!(PX4_CUSTOM_MAIN_MODE_OFFBOARD, 6);
}

#[test]
fn a_changed_definition_is_caught() {
    let d = definition::<ActuatorMotors>();
    let text = std::fs::read_to_string(repo().join("px4/msg/ActuatorMotors.msg"))
        .unwrap()
        .replace("float32[12] control", "float32[16] control");
    assert_ne!(parse(&text).fields, d.fields);
}

/// Where PX4 keeps a message: versioned ones under `msg/versioned/`.
fn px4_file(px4: &Path, name: &str) -> Option<PathBuf> {
    [px4.join("msg/versioned"), px4.join("msg")]
        .into_iter()
        .map(|dir| dir.join(format!("{name}.msg")))
        .find(|p| p.exists())
}

#[test]
fn the_copies_are_the_px4_trees_when_px4_dir_is_set() {
    let Some(px4) = std::env::var_os("PX4_DIR").map(PathBuf::from) else {
        eprintln!("skipped: PX4_DIR is not set (a PX4 source tree to compare px4/msg/ with)");
        return;
    };
    for name in [
        OffboardControlMode::NAME,
        ActuatorMotors::NAME,
        VehicleCommand::NAME,
    ] {
        let theirs = px4_file(&px4, name).unwrap_or_else(|| panic!("{name}.msg not in {}", px4.display()));
        let ours = repo().join("px4/msg").join(format!("{name}.msg"));
        assert_eq!(
            std::fs::read_to_string(&ours).unwrap(),
            std::fs::read_to_string(&theirs).unwrap(),
            "px4/msg/{name}.msg differs from {}",
            theirs.display()
        );
    }
    // PX4's main modes count up from MANUAL = 1 (px4_custom_mode.h).
    let header = std::fs::read_to_string(px4.join("src/modules/commander/px4_custom_mode.h")).unwrap();
    let modes: Vec<&str> = header
        .split("enum PX4_CUSTOM_MAIN_MODE {")
        .nth(1)
        .and_then(|rest| rest.split('}').next())
        .expect("enum PX4_CUSTOM_MAIN_MODE in px4_custom_mode.h")
        .split(',')
        .map(|m| m.split('=').next().unwrap_or("").trim())
        .collect();
    assert_eq!(modes[0], "PX4_CUSTOM_MAIN_MODE_MANUAL");
    let offboard = modes
        .iter()
        .position(|m| *m == "PX4_CUSTOM_MAIN_MODE_OFFBOARD")
        .unwrap()
        + 1;
    assert_eq!(usize::from(PX4_CUSTOM_MAIN_MODE_OFFBOARD), offboard);
    let yaml = px4.join("src/modules/uxrce_dds_client/dds_topics.yaml");
    assert_eq!(
        std::fs::read_to_string(repo().join("px4/dds_topics.yaml")).unwrap(),
        std::fs::read_to_string(&yaml).unwrap(),
        "px4/dds_topics.yaml differs from {}",
        yaml.display()
    );
}
