//! Independent check of the DroneCAN v0 codec against pydronecan 1.0.27, both directions.
//!
//! Runs `tests/peers/dronecan_peer.py` with the interpreter named by `VALHIL_PYTHON`
//! (default `python3`), which must have pydronecan: `pip install dronecan==1.0.27`.
//! Without it this test fails (it is never skipped).
//!
//! - pydronecan -> Rust: pydronecan encodes random messages with its own transfer machinery
//!   (`Transfer.to_frames`); we decode its frames and compare every field, bit for bit, with
//!   pydronecan's own decoding; we re-encode the original field values and compare the frames
//!   byte for byte.
//! - Rust -> pydronecan: we encode random messages (values across the whole range of our field
//!   types, so saturation is exercised); pydronecan decodes our frames (`Transfer.from_frames`,
//!   which checks the CRC and tail bytes), compares the fields with its own view of the same
//!   input values, and compares our frames with its own encoding byte for byte.
//! - Data type IDs, signatures and transfer CRC seeds; the float16 conversions (all 65536
//!   halves, and 20000 random floats).

mod dronecan_common;
mod peers;

use serde_json::{Value, json};
use std::io::Write;
use std::process::{Command, Stdio};
use std::sync::OnceLock;
use valhil_drivers::dronecan::float16::{f16_from_f32, f32_from_f16};
use valhil_drivers::dronecan::*;

const MESSAGES_PER_TYPE: usize = 1000;
const SEED_PY: u64 = 20_240_601;
const SEED_RUST: u64 = 0x5EED_DC0D;
const INSTALL_HINT: &str = "set VALHIL_PYTHON to a Python interpreter with pydronecan \
    (`pip install dronecan==1.0.27`)";

use peers::python;

fn peer_script() -> std::path::PathBuf {
    peers::script("dronecan_peer.py")
}

/// Runs the peer with `args`, feeding `input` on stdin; returns its JSON output.
fn run_peer(args: &[&str], input: Option<String>) -> Value {
    let py = python();
    let mut child = Command::new(&py)
        .arg(peer_script())
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot run the Python peer with `{py}`: {e}; {INSTALL_HINT}"));
    let mut stdin = child.stdin.take().expect("stdin piped");
    // Write from a thread: the peer may fill its stdout pipe before reading all its input.
    let writer = std::thread::spawn(move || {
        if let Some(input) = input {
            stdin.write_all(input.as_bytes())
        } else {
            Ok(())
        }
    });
    let out = child.wait_with_output().expect("peer output");
    writer
        .join()
        .expect("writer thread")
        .expect("writing to the peer");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "Python peer `{py} {} {}` failed ({}): {stderr}\n{INSTALL_HINT}",
        peer_script().display(),
        args.join(" "),
        out.status
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("Python peer printed invalid JSON ({e}); stderr: {stderr}"))
}

/// pydronecan's random messages, generated once for every test in this file.
fn generated() -> &'static Value {
    static GEN: OnceLock<Value> = OnceLock::new();
    GEN.get_or_init(|| {
        run_peer(
            &[
                "generate",
                &MESSAGES_PER_TYPE.to_string(),
                &SEED_PY.to_string(),
            ],
            None,
        )
    })
}

fn u(v: &Value, k: &str) -> u64 {
    v[k].as_u64()
        .unwrap_or_else(|| panic!("{k} missing or not a u64 in {v}"))
}

#[test]
fn pydronecan_frames_decode_and_reencode_identically() {
    let peer = generated();
    assert_eq!(peer["pydronecan"], "1.0.27", "{INSTALL_HINT}");
    let messages = peer["messages"].as_array().expect("messages");
    assert_eq!(messages.len(), MESSAGES_PER_TYPE * KNOWN_MESSAGES.len());

    let mut failures = Vec::new();
    let mut per_type = std::collections::BTreeMap::<String, usize>::new();
    let mut multi_frame = 0;
    for (i, m) in messages.iter().enumerate() {
        let name = m["type"].as_str().expect("type");
        let frames = dronecan_common::frames_from_json(&m["frames"]);
        if frames.len() > 1 {
            multi_frame += 1;
        }
        let source = NodeId::new(u(m, "source") as u8).expect("node id");
        let priority = Priority::new(u(m, "priority") as u8).expect("priority");
        let tid = TransferId::new(u(m, "transfer_id") as u8).expect("transfer id");

        // Decode pydronecan's frames.
        match dronecan_common::decode_frames(&frames) {
            Ok(r) => {
                if dronecan_common::type_name(&r.message) != name {
                    failures.push(format!("#{i}: {name} decoded as {:?}", r.message.info()));
                } else if dronecan_common::to_json(&r.message) != m["decoded"] {
                    failures.push(format!(
                        "#{i} {name}: fields differ\n  pydronecan {}\n  ours       {}",
                        m["decoded"],
                        dronecan_common::to_json(&r.message)
                    ));
                }
                if r.id.source() != Some(source)
                    || r.id.priority != priority
                    || r.transfer_id != tid
                {
                    failures.push(format!(
                        "#{i} {name}: header decoded as {:?} {:?}",
                        r.id, r.transfer_id
                    ));
                }
            }
            Err(e) => failures.push(format!("#{i} {name}: pydronecan frames rejected: {e}")),
        }

        // Encode the same input values: same frames, byte for byte.
        let original = dronecan_common::from_json(name, &m["fields"]);
        let ours = encode_known(&original, source, priority, tid);
        if dronecan_common::frames_to_json(&ours) != m["frames"] {
            failures.push(format!(
                "#{i} {name}: frames differ\n  pydronecan {}\n  ours       {}",
                m["frames"],
                dronecan_common::frames_to_json(&ours)
            ));
        }
        *per_type.entry(name.to_string()).or_default() += 1;
    }
    assert!(
        failures.is_empty(),
        "{} of {} pydronecan messages mismatch; first ones:\n{}",
        failures.len(),
        messages.len(),
        failures
            .iter()
            .take(10)
            .cloned()
            .collect::<Vec<_>>()
            .join("\n")
    );
    for info in KNOWN_MESSAGES {
        assert_eq!(
            per_type.get(info.name),
            Some(&MESSAGES_PER_TYPE),
            "{}",
            info.name
        );
    }
    // The random sizes produce plenty of multi-frame transfers.
    assert!(
        multi_frame > 2000,
        "only {multi_frame} multi-frame transfers"
    );
}

#[test]
fn rust_frames_decode_in_pydronecan_and_match_its_encoding() {
    let mut rng = dronecan_common::Rng::new(SEED_RUST);
    let mut request = Vec::new();
    let mut multi_frame = 0;
    for type_index in 0..KNOWN_MESSAGES.len() {
        for _ in 0..MESSAGES_PER_TYPE {
            let msg = rng.message(type_index);
            let source = NodeId::new(1 + rng.below(127) as u8).expect("node id");
            let priority = Priority::new(rng.below(32) as u8).expect("priority");
            let tid = TransferId::wrapping(rng.below(32) as u8);
            let frames = encode_known(&msg, source, priority, tid);
            if frames.len() > 1 {
                multi_frame += 1;
            }
            request.push(json!({
                "type": dronecan_common::type_name(&msg),
                "source": source.get(),
                "priority": priority.get(),
                "transfer_id": tid.get(),
                "fields": dronecan_common::to_json(&msg),
                "frames": dronecan_common::frames_to_json(&frames),
            }));
        }
    }
    assert!(
        multi_frame > 2000,
        "only {multi_frame} multi-frame transfers"
    );
    let n = request.len();
    let input = json!({ "messages": request }).to_string();
    let result = run_peer(&["check"], Some(input));
    assert_eq!(
        result["failure_count"], 0,
        "pydronecan disagrees with our encoding: {:#}",
        result["failures"]
    );
    assert_eq!(u(&result, "checked"), n as u64);
    assert_eq!(u(&result, "frames_identical"), n as u64);
}

#[test]
fn data_type_ids_and_signatures_match_pydronecan() {
    let types = generated()["types"].as_array().expect("types");
    let nested = [
        (Timestamp::NAME, Timestamp::SIGNATURE),
        (EcefPositionVelocity::NAME, EcefPositionVelocity::SIGNATURE),
    ];
    let mut seen = 0;
    for t in types {
        let name = t["name"].as_str().expect("name");
        let signature = u(t, "signature");
        if let Some(info) = KNOWN_MESSAGES.iter().find(|m| m.name == name) {
            assert_eq!(u64::from(info.data_type_id), u(t, "data_type_id"), "{name}");
            assert_eq!(info.signature, signature, "{name}: signature");
            assert_eq!(
                u64::from(crc::TransferCrc::new(info.signature).value()),
                u(t, "base_crc"),
                "{name}: CRC seed"
            );
            seen += 1;
        } else {
            let (_, sig) = nested
                .iter()
                .find(|(n, _)| *n == name)
                .unwrap_or_else(|| panic!("unexpected type {name}"));
            assert_eq!(*sig, signature, "{name}: signature");
            seen += 1;
        }
    }
    assert_eq!(seen, KNOWN_MESSAGES.len() + nested.len());
}

#[test]
fn float16_conversions_match_pydronecan() {
    let table = &generated()["float16"];
    let halves = table["f16_to_f32"].as_array().expect("f16_to_f32");
    assert_eq!(halves.len(), 65536);
    for pair in halves {
        let (h, f) = (
            pair[0].as_u64().unwrap() as u16,
            pair[1].as_u64().unwrap() as u32,
        );
        let ours = f32_from_f16(h);
        if ours.is_nan() {
            // Signalling NaN halves: pydronecan returns a Python float (a double), and the
            // f32 -> f64 -> f32 round trip sets the quiet bit; libuavcan and we keep it clear.
            // Everything else (sign, payload) must match.
            assert_eq!(ours.to_bits() | 0x0040_0000, f, "f32_from_f16({h:#06x})");
        } else {
            assert_eq!(ours.to_bits(), f, "f32_from_f16({h:#06x})");
        }
    }
    let floats = table["f32_to_f16"].as_array().expect("f32_to_f16");
    assert!(floats.len() >= 20000);
    for pair in floats {
        let (f, h) = (
            pair[0].as_u64().unwrap() as u32,
            pair[1].as_u64().unwrap() as u16,
        );
        assert_eq!(
            f16_from_f32(f32::from_bits(f)),
            h,
            "f16_from_f32({f:#010x})"
        );
    }
}
