//! Every parser fed from outside the program, driven with generated input by bolero inside
//! `cargo test` (a bounded number of inputs per target; `cargo bolero test` or `cargo fuzz`
//! run the same targets for longer, docs/faults.md). Each must return a value or an error and
//! never panic; where there is an encoder, what decodes must encode back to the same value.
//! Text formats are fuzzed two ways: arbitrary strings, and a valid file with bytes changed,
//! since random text is almost never TOML at all.

use bolero::check;
use std::io::Cursor;

/// Inputs per target under `cargo test` (each target runs in well under a second).
const ITERATIONS: usize = 4000;

/// A valid text with the bytes at the given positions replaced (positions wrap).
fn mutate(base: &str, edits: &[(u16, u8)]) -> String {
    let mut b = base.as_bytes().to_vec();
    for &(at, v) in edits {
        let i = at as usize % b.len();
        b[i] = v;
    }
    String::from_utf8_lossy(&b).into_owned()
}

#[test]
fn ping_protocol_stream() {
    check!().with_iterations(ITERATIONS).for_each(|bytes: &[u8]| {
        let mut d = cavepi_ping::StreamDecoder::new();
        let cut = bytes.len() / 3;
        d.push(&bytes[..cut]);
        d.push(&bytes[cut..]);
        let mut n = 0;
        while let Some(r) = d.next_frame() {
            n += 1;
            assert!(n <= bytes.len() + 1, "the decoder does not advance");
            let Ok(frame) = r else { continue };
            let enc = frame.encode().expect("a decoded frame encodes");
            let (back, used) = cavepi_ping::Frame::decode(&enc).expect("and decodes again");
            assert_eq!((back, used), (frame.clone(), enc.len()));
            if let Ok(m) = cavepi_ping::Message::from_frame(&frame) {
                let again = cavepi_ping::Message::from_frame(&m.to_frame(frame.src_device_id, frame.dst_device_id));
                assert_eq!(again.as_ref().ok(), Some(&m), "{m:?}");
            }
        }
    });
}

#[test]
fn camera_frame_stream() {
    check!().with_iterations(ITERATIONS).for_each(|bytes: &[u8]| {
        let mut r = Cursor::new(bytes);
        for _ in 0..=bytes.len() / 16 {
            match cavepi_vehicle::camera_stream::read_frame(&mut r) {
                Ok(Some(_)) => continue,
                Ok(None) | Err(_) => break,
            }
        }
    });
    // a valid header in front of the bytes, so the sizes are what varies
    check!().with_iterations(ITERATIONS).with_type::<(u16, u16, Vec<u8>)>().for_each(|(w, h, px)| {
        let mut s = b"CPF1".to_vec();
        s.extend_from_slice(&w.to_le_bytes());
        s.extend_from_slice(&h.to_le_bytes());
        s.extend_from_slice(&7u64.to_le_bytes());
        s.extend_from_slice(px);
        if let Ok(Some((_, img))) = cavepi_vehicle::camera_stream::read_frame(&mut Cursor::new(&s)) {
            assert_eq!((img.width, img.height, img.data.len()), (*w as u32, *h as u32, *w as usize * *h as usize * 3));
        }
    });
}

#[test]
fn udp_fallback_datagrams_and_observations() {
    check!().with_iterations(ITERATIONS).for_each(|bytes: &[u8]| {
        if let Ok((kind, data)) = cavepi_ros2::fallback::parse_datagram(bytes) {
            let again = cavepi_ros2::fallback::datagram(&kind, data.clone());
            assert_eq!(cavepi_ros2::fallback::parse_datagram(again.as_bytes()), Ok((kind, data)));
        }
        let _ = cavepi_ros2::observation::StampedObservation::from_json(&String::from_utf8_lossy(bytes));
    });
}

#[test]
fn ros2_messages_from_the_wire() {
    use byteorder::LittleEndian;
    use cavepi_ros2::msg::{Image, Imu, Int32, StringMsg};
    check!().with_iterations(ITERATIONS).for_each(|bytes: &[u8]| {
        let _ = cdr_encoding::from_bytes::<Int32, LittleEndian>(bytes);
        let _ = cdr_encoding::from_bytes::<StringMsg, LittleEndian>(bytes);
        let _ = cdr_encoding::from_bytes::<Imu, LittleEndian>(bytes);
        if let Ok((img, _)) = cdr_encoding::from_bytes::<Image, LittleEndian>(bytes) {
            let _ = cavepi_ros2::observation::image_to_rgb(&img);
        }
    });
}

#[test]
fn world_toml() {
    let base = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../worlds/cave-grotto.toml")).unwrap();
    check!().with_iterations(ITERATIONS / 4).with_type::<Vec<(u16, u8)>>().for_each(|edits| {
        // a file that validates must build (World::new panics only on an unvalidated spec)
        if let Ok(spec) = cavepi_sim::world::WorldSpec::from_toml(&mutate(&base, edits), "fuzz.toml") {
            let _ = cavepi_sim::world::World::new(spec);
        }
    });
    check!().with_iterations(ITERATIONS).for_each(|bytes: &[u8]| {
        let _ = cavepi_sim::world::WorldSpec::from_toml(&String::from_utf8_lossy(bytes), "fuzz.toml");
    });
}

#[test]
fn config_overrides_and_files() {
    let base = cavepi_sim::runner::RunConfig::default();
    let text = toml::to_string(&base).unwrap();
    check!().with_iterations(ITERATIONS / 4).with_type::<Vec<(u16, u8)>>().for_each(|edits| {
        if let Ok(table) = toml::from_str::<toml::Table>(&mutate(&text, edits)) {
            if let Ok(cfg) = base.with_table(table) {
                cfg.validate().expect("with_table validates what it returns");
            }
        }
    });
    check!().with_iterations(ITERATIONS).with_type::<Vec<String>>().for_each(|sets| {
        let _ = base.with_overrides(sets);
    });
    check!().with_iterations(ITERATIONS).with_type::<String>().for_each(|s| {
        let _ = cavepi_sim::faults::FaultSpec::parse(s);
    });
}

#[test]
fn connection_strings() {
    check!().with_iterations(ITERATIONS).with_type::<String>().for_each(|s| {
        if let Ok(u) = s.parse::<cavepi_mavlink::LinkUrl>() {
            let _ = u.to_string();
        }
        let _ = cavepi_vehicle::CameraSource::parse_streamed(s, "--down-camera");
        let _ = cavepi_ros2::topics::Topic::parse(s);
    });
}

#[test]
fn qr_codes() {
    use cavepi_core::messages::DiverCommand;
    check!().with_iterations(ITERATIONS).with_type::<i64>().for_each(|&v| {
        let c = DiverCommand::from_qr_int(v);
        assert_eq!(c != DiverCommand::Keep, v == 0 || v == 1, "{v}");
    });
}

#[test]
fn mavlink_messages_to_our_link_and_emulator() {
    use cavepi_mavlink::dialect::MavMessage;
    use mavlink::{MavHeader, MavlinkVersion, Message};
    check!().with_iterations(ITERATIONS).with_type::<(u8, u8, Vec<u8>)>().for_each(|(pick, sys, payload)| {
        // the messages either side reads (HEARTBEAT, SYS_STATUS, SET_MODE, ATTITUDE,
        // COMMAND_LONG, COMMAND_ACK, MANUAL_CONTROL, SCALED_PRESSURE2, RC_CHANNELS_OVERRIDE,
        // SERVO_OUTPUT_RAW, ...), or any id
        const IDS: [u32; 12] = [0, 1, 11, 30, 76, 77, 69, 137, 70, 36, 24, 253];
        let id = IDS.get(*pick as usize).copied().unwrap_or(*pick as u32);
        let Ok(msg) = MavMessage::parse(MavlinkVersion::V2, id, payload) else { return };
        let header = MavHeader { system_id: *sys as u32, component_id: 1, sequence: 0 };
        let mut link = cavepi_mavlink::LinkCore::new(cavepi_mavlink::LinkConfig::default());
        link.handle(1.0, &header, &msg);
        let _ = link.poll(1.1);
        let _ = link.take_events();
        let mut sub = cavepi_mavlink::SubEmulator::new(cavepi_mavlink::EmulatorConfig::default());
        let _ = sub.handle(1.0, &header, &msg);
        let _ = sub.poll(1.1, &cavepi_mavlink::SubState::at_depth(0.5));
        sub.check_failsafes(1.2);
    });
}
