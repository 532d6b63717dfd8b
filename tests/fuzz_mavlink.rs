//! Fuzzing the link's input (issue #9, part 1) on stable Rust (proptest;
//! cargo-fuzz needs nightly), target `link_bytes`: random datagrams and
//! byte streams — noise, CRC-valid frames with random payloads and message
//! ids, adversarial messages corrupted and truncated — through `MavLink`
//! decode → `protocol::telemetry` → a decision core. Invariants: no panic, no
//! hang, every datagram accounted for in the link's counts, and every
//! command the core gives finite and in [0, 1]. Raw bytes are what an
//! attacker on the link controls, so this is the first wall.
//!
//! Budget and regressions: see `tests/common/fuzz/mod.rs`.

mod common;
#[path = "common/fuzz/mod.rs"]
mod fuzz;

use std::io;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use fuzz::cores::{core_choice, make_core, tick_checked, CoreChoice, Coverage};
use fuzz::frames::{chunks, frame, message, rt, sender32, Script, AUTOPILOT, KEY};
use fuzz::{budget, fuzz, long_budget, Outcome};
use mavlink::dialects::ardupilotmega::{self as dialect, MavMessage};
use mavlink::{MavHeader, Message, MessageData};
use propguard::autopilot::OutputDecoder;
use propguard::link::{Framing, MavLink, SigningKey};
use proptest::prelude::*;
use proptest::test_runner::TestCaseError;

/// Cases: (default run, long run).
const LINK_BYTES: (u32, u32) = (512, 100_000);

// ================================================================ pieces of a link's input

/// A MAVLink 2 frame with a correct CRC around any payload and message id
/// (so that decoding gets past the checksum to the message parser).
fn raw_frame(msgid: u32, payload: &[u8], sysid: u8, compid: u8, signature: Option<&[u8; 13]>) -> Vec<u8> {
    let len = payload.len().min(255);
    let mut f = vec![
        0xFD,
        len as u8,
        u8::from(signature.is_some()),
        0,
        0,
        sysid,
        compid,
    ];
    f.extend_from_slice(&msgid.to_le_bytes()[..3]);
    f.extend_from_slice(&payload[..len]);
    let crc = mavlink::calculate_crc(&f[1..], MavMessage::extra_crc(msgid));
    f.extend_from_slice(&crc.to_le_bytes());
    if let Some(s) = signature {
        f.extend_from_slice(s);
    }
    f
}

/// The message ids the daemon reads (and a few it does not).
const TELEMETRY_IDS: [u32; 9] = [
    dialect::ATTITUDE_QUATERNION_DATA::ID,
    dialect::LOCAL_POSITION_NED_DATA::ID,
    dialect::ODOMETRY_DATA::ID,
    dialect::ACTUATOR_OUTPUT_STATUS_DATA::ID,
    dialect::POSITION_TARGET_LOCAL_NED_DATA::ID,
    dialect::HEARTBEAT_DATA::ID,
    dialect::EXTENDED_SYS_STATE_DATA::ID,
    dialect::STATUSTEXT_DATA::ID,
    dialect::COMMAND_LONG_DATA::ID,
];

/// Pieces of a link's input.
#[derive(Debug, Clone)]
enum Piece {
    /// Random bytes.
    Noise(Vec<u8>),
    /// A CRC-valid frame with a random payload.
    Raw {
        msgid: u32,
        payload: Vec<u8>,
        sender: (u8, u8),
        signature: Option<[u8; 13]>,
    },
    /// An adversarial message, framed properly, then maybe cut or bit-flipped.
    Message {
        message: Box<MavMessage>,
        sender: (u32, u8),
        signed: bool,
        cut: Option<usize>,
        flips: Vec<(usize, u8)>,
    },
}

fn sender() -> impl Strategy<Value = (u8, u8)> {
    prop_oneof![4 => Just(AUTOPILOT), 1 => any::<(u8, u8)>()]
}

fn piece() -> impl Strategy<Value = Piece> {
    prop_oneof![
        2 => prop::collection::vec(any::<u8>(), 0..300).prop_map(Piece::Noise),
        // Noise that looks like frame starts.
        1 => prop::collection::vec(prop::sample::select(vec![0xFDu8, 0xFE, 0x00, 0xFF, 0x01, 0x09]), 0..64).prop_map(Piece::Noise),
        3 => (
            prop_oneof![3 => prop::sample::select(TELEMETRY_IDS.to_vec()), 1 => 0u32..(1 << 24)],
            prop::collection::vec(any::<u8>(), 0..260),
            sender(),
            prop::option::weighted(0.2, any::<[u8; 13]>()),
        )
            .prop_map(|(msgid, payload, sender, signature)| Piece::Raw {
                msgid,
                payload,
                sender,
                signature,
            }),
        4 => (
            message(),
            sender32(),
            any::<bool>(),
            prop::option::weighted(0.15, 0usize..300),
            prop::collection::vec((0usize..300, 1u8..=255), 0..2),
        )
            .prop_map(|(message, sender, signed, cut, flips)| Piece::Message {
                message: Box::new(message),
                sender,
                signed,
                cut,
                flips,
            }),
    ]
}

fn piece_bytes(p: &Piece, signing: &mavlink::SigningData, seq: u8) -> Vec<u8> {
    match p {
        Piece::Noise(b) => b.clone(),
        Piece::Raw {
            msgid,
            payload,
            sender,
            signature,
        } => raw_frame(*msgid, payload, sender.0, sender.1, signature.as_ref()),
        Piece::Message {
            message,
            sender,
            signed,
            cut,
            flips,
        } => {
            let h = MavHeader {
                system_id: sender.0,
                component_id: sender.1,
                sequence: seq,
            };
            let mut b = frame(h, message, signed.then_some(signing));
            if let Some(c) = cut {
                b.truncate(*c);
            }
            for &(at, x) in flips {
                if !b.is_empty() {
                    let n = b.len();
                    b[at % n] ^= x;
                }
            }
            b
        }
    }
}

// ================================================================ target: link bytes

#[derive(Debug, Clone)]
struct LinkCase {
    /// Each inner vec is one datagram (or, on a stream, concatenated).
    datagrams: Vec<Vec<Piece>>,
    stream: Option<Vec<usize>>,
    signing: bool,
    core: CoreChoice,
}

fn link_case() -> impl Strategy<Value = LinkCase> {
    (
        prop::collection::vec(prop::collection::vec(piece(), 0..4), 1..24),
        prop::option::of(prop::collection::vec(1usize..300, 1..6)),
        prop::bool::weighted(0.25),
        core_choice(),
    )
        .prop_map(|(datagrams, stream, signing, core)| LinkCase {
            datagrams,
            stream,
            signing,
            core,
        })
}

fn target_link_bytes(cases: u32, random: bool) -> Outcome {
    let cov = Coverage::default();
    let out = fuzz("link_bytes", file!(), cases, random, link_case(), |case| {
        let signing = mavlink::SigningData::from_config(mavlink::SigningConfig::new(KEY, 0, true, false));
        let datagrams: Vec<Vec<u8>> = case
            .datagrams
            .iter()
            .enumerate()
            .map(|(i, d)| d.iter().flat_map(|p| piece_bytes(p, &signing, i as u8)).collect())
            .collect();
        let (incoming, framing) = match &case.stream {
            Some(sizes) => (chunks(&datagrams.concat(), sizes), Framing::Stream),
            None => (datagrams.into(), Framing::Datagram),
        };
        let n_in = incoming.len() as u64;
        let transport = Script {
            incoming,
            framing,
            sent: Arc::default(),
            done: None,
            drained: false,
        };
        let key = SigningKey::from_bytes(KEY);
        let mut mav = MavLink::new(transport, (1, 191), AUTOPILOT, Duration::from_millis(50))
            .with_signing(case.signing.then_some(&key));
        // The synchronous core is fed as the loop feeds it.
        let mut core = make_core(case.core, false);
        let mut received = 0u64;
        let mut outputs = OutputDecoder::new((1000.0, 2000.0));
        let r: Result<(), TestCaseError> = rt().block_on(async {
            loop {
                let m = tokio::time::timeout(Duration::from_secs(5), mav.recv())
                    .await
                    .map_err(|_| TestCaseError::fail("MavLink::recv hangs"))?;
                let m = match m {
                    Ok(Some(m)) => m,
                    Ok(None) => return Err(TestCaseError::fail("receive timed out on a scripted transport")),
                    Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(()),
                    Err(e) => return Err(TestCaseError::fail(format!("recv: {e}"))),
                };
                received += 1;
                if let Some(sample) = outputs.telemetry(&m) {
                    if let Some(t) = core.push(&sample) {
                        tick_checked(&mut core, t, &cov)?;
                    }
                }
            }
        });
        r?;
        let c = mav.counts;
        prop_assert_eq!(c.accepted, received, "{:?}", c);
        if framing == Framing::Datagram {
            // Every datagram is accounted for: a frame in it was counted, or it was garbage.
            let counted = c.garbage + c.accepted + c.wrong_sender + c.unsigned + c.bad_signature;
            prop_assert!(counted >= n_in, "{n_in} datagrams, {:?}", c);
        }
        cov.accepted.fetch_add(c.accepted, Ordering::Relaxed);
        cov.garbage.fetch_add(c.garbage, Ordering::Relaxed);
        Ok(())
    });
    cov.print("link_bytes");
    out
}

#[test]
fn fuzz_link_bytes() {
    let (cases, random) = budget(LINK_BYTES);
    target_link_bytes(cases, random).check();
}

/// The fixed long budget, with a random seed (scripts/robustness.sh):
/// `cargo test --test fuzz_mavlink -- --ignored --nocapture`.
#[test]
#[ignore = "long: minutes; run by hand (see tests/common/fuzz/mod.rs)"]
fn fuzz_long_budget() {
    long_budget(|| vec![target_link_bytes(LINK_BYTES.1, true)]);
}
