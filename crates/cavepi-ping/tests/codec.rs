//! Codec tests: exact bytes of known frames, round trips, garbage, resynchronisation, bad
//! checksums, and a seeded property loop of random frames cut into random chunks.

use cavepi_core::rng::Rng;
use cavepi_ping::frame::DEFAULT_MAX_PAYLOAD_LEN;
use cavepi_ping::{checksum, ids, Distance, Frame, FrameError, GeneralInfo, Message, MessageError, Profile};
use cavepi_ping::{ProtocolVersion, StreamDecoder};

fn drain(dec: &mut StreamDecoder) -> Vec<Result<Frame, FrameError>> {
    std::iter::from_fn(|| dec.next_frame()).collect()
}

#[test]
fn general_request_for_distance_has_known_bytes() {
    // 'B' 'R', len 2, id 6, src 0, dst 0, requested 1212 = 0x04BC
    // checksum = 0x42 + 0x52 + 0x02 + 0x06 + 0xBC + 0x04 = 66 + 82 + 2 + 6 + 188 + 4 = 348 = 0x015C
    let bytes = Message::GeneralRequest { requested_id: 1212 }.encode(0, 0).unwrap();
    assert_eq!(bytes, [0x42, 0x52, 0x02, 0x00, 0x06, 0x00, 0x00, 0x00, 0xBC, 0x04, 0x5C, 0x01]);
}

#[test]
fn distance_simple_has_known_bytes() {
    // id 1211 = 0x04BB, len 5, src 1, dst 2, 1500 mm = 0x05DC, 95 % = 0x5F
    // checksum = 66 + 82 + 5 + 0 + 187 + 4 + 1 + 2 + 220 + 5 + 0 + 0 + 95 = 667 = 0x029B
    let bytes = Message::DistanceSimple { distance_mm: 1500, confidence_pct: 95 }.encode(1, 2).unwrap();
    let want = [0x42, 0x52, 0x05, 0x00, 0xBB, 0x04, 0x01, 0x02, 0xDC, 0x05, 0x00, 0x00, 0x5F, 0x9B, 0x02];
    assert_eq!(bytes, want);
    let (frame, n) = Frame::decode(&want).unwrap();
    assert_eq!(n, want.len());
    assert_eq!((frame.src_device_id, frame.dst_device_id), (1, 2));
    assert_eq!(Message::from_frame(&frame).unwrap(), Message::DistanceSimple { distance_mm: 1500, confidence_pct: 95 });
}

#[test]
fn distance_field_order_matches_ping_protocol() {
    let d = Distance {
        distance_mm: 0x0403_0201,
        confidence_pct: 0x0605,
        transmit_duration_us: 0x0807,
        ping_number: 0x0C0B_0A09,
        scan_start_mm: 0x100F_0E0D,
        scan_length_mm: 0x1413_1211,
        gain_setting: 0x1817_1615,
    };
    let p = Message::Distance(d).payload();
    assert_eq!(p, (1u8..=24).collect::<Vec<_>>());
}

#[test]
fn checksum_wraps_at_16_bits() {
    let f = Frame::new(0x1234, vec![0xFF; 300]);
    let bytes = f.encode().unwrap();
    // 66 + 82 + 0x2C + 0x01 + 0x34 + 0x12 = 263; 263 + 300 * 255 = 76763; 76763 - 65536 = 11227
    assert_eq!(checksum(&bytes[..bytes.len() - 2]), 11227);
    assert_eq!(&bytes[bytes.len() - 2..], &11227u16.to_le_bytes());
}

fn sample_messages() -> Vec<Message> {
    let d = Distance {
        distance_mm: 4_294_967_295,
        confidence_pct: 100,
        transmit_duration_us: 65_535,
        ping_number: 7,
        scan_start_mm: 300,
        scan_length_mm: 100_000,
        gain_setting: 6,
    };
    vec![
        Message::Ack { acked_id: 1004 },
        Message::Nack { nacked_id: 1300, message: "not emulated".into() },
        Message::ProtocolVersion(ProtocolVersion { major: 1, minor: 2, patch: 3 }),
        Message::GeneralRequest { requested_id: 1211 },
        Message::LegacyRequest { requested_id: 1212 },
        Message::SetPingInterval { ping_interval_ms: 250 },
        Message::GeneralInfo(GeneralInfo {
            firmware_version_major: 3,
            firmware_version_minor: 29,
            voltage_5_mv: 5012,
            ping_interval_ms: 100,
            gain_setting: 2,
            mode_auto: 1,
        }),
        Message::DistanceSimple { distance_mm: 0, confidence_pct: 0 },
        Message::Distance(d),
        Message::Profile(Profile { distance: d, profile_data: (0..200).map(|i| i as u8).collect() }),
        Message::Profile(Profile { distance: d, profile_data: vec![] }),
        Message::ContinuousStart { id: 1212 },
        Message::ContinuousStop { id: 1212 },
        Message::Unknown { message_id: 4242, payload: vec![1, 2, 3] },
        Message::Unknown { message_id: 9, payload: vec![] },
    ]
}

#[test]
fn every_message_round_trips() {
    for m in sample_messages() {
        let bytes = m.encode(3, 4).unwrap();
        let (frame, n) = Frame::decode(&bytes).unwrap();
        assert_eq!(n, bytes.len());
        assert_eq!(frame.message_id, m.message_id());
        assert_eq!(Message::from_frame(&frame).unwrap(), m, "{m:?}");
    }
}

#[test]
fn wrong_payload_lengths_are_errors_not_panics() {
    for (id, len) in [(ids::DISTANCE, 23), (ids::DISTANCE, 25), (ids::DISTANCE_SIMPLE, 4), (ids::GENERAL_REQUEST, 1)] {
        let err = Message::from_frame(&Frame::new(id, vec![0; len])).unwrap_err();
        assert!(
            matches!(err, MessageError::PayloadLength { message_id, found, .. } if message_id == id && found == len)
        );
    }
    // a profile whose count disagrees with its data
    let mut p = Message::Profile(Profile { distance: Distance::default(), profile_data: vec![9; 10] }).payload();
    p.pop();
    assert!(Message::from_frame(&Frame::new(ids::PROFILE, p)).is_err());
    // every short payload of every known id, and the empty ones
    for id in [1, 2, 5, 6, 1004, 1210, 1211, 1212, 1300, 1400, 1401] {
        for len in 0..30 {
            let _ = Message::from_frame(&Frame::new(id, vec![0xAB; len]));
        }
    }
}

#[test]
fn nack_text_drops_trailing_nuls() {
    let f = Frame::new(ids::NACK, vec![0x0C, 0x05, b'n', b'o', 0, 0]);
    assert_eq!(Message::from_frame(&f).unwrap(), Message::Nack { nacked_id: 1292, message: "no".into() });
}

#[test]
fn one_shot_decode_reports_bad_start_and_truncation() {
    let good = Message::Ack { acked_id: 5 }.encode(0, 0).unwrap();
    assert_eq!(Frame::decode(&good[1..]).unwrap_err(), FrameError::BadStart { offset: 0 });
    assert_eq!(Frame::decode(&good[..5]).unwrap_err(), FrameError::Truncated { needed: 8, have: 5 });
    assert_eq!(Frame::decode(&good[..9]).unwrap_err(), FrameError::Truncated { needed: 12, have: 9 });
    assert_eq!(Frame::decode(&[]).unwrap_err(), FrameError::Truncated { needed: 2, have: 0 });
    let too_long = Frame::new(1, vec![0; 70_000]).encode().unwrap_err();
    assert!(matches!(too_long, FrameError::PayloadTooLong { len: 70_000, .. }));
}

#[test]
fn garbage_before_and_between_frames_is_skipped() {
    let a = Message::Ack { acked_id: 1 }.encode(0, 0).unwrap();
    let b = Message::DistanceSimple { distance_mm: 2, confidence_pct: 3 }.encode(0, 0).unwrap();
    let mut s = b"\x00\xffRRxyz".to_vec(); // 7 bytes, two 'R's but no 'B'
    s.extend_from_slice(&a);
    s.extend_from_slice(b"B\x00BBq"); // a lone 'B', then "BB": 5 bytes
    s.extend_from_slice(&b);
    let mut dec = StreamDecoder::new();
    dec.push(&s);
    let got: Vec<Frame> = drain(&mut dec).into_iter().map(Result::unwrap).collect();
    assert_eq!(got, vec![Frame::decode(&a).unwrap().0, Frame::decode(&b).unwrap().0]);
    assert_eq!(dec.stats().skipped_bytes, 12);
    assert_eq!(dec.stream_offset(), s.len() as u64);
    assert_eq!(dec.buffered_len(), 0);
}

#[test]
fn bad_checksum_names_the_frame_offset_and_the_next_frame_survives() {
    let good = Message::Distance(Distance { distance_mm: 1234, ..Distance::default() }).encode(0, 0).unwrap();
    let mut bad = Message::Ack { acked_id: 7 }.encode(0, 0).unwrap();
    *bad.last_mut().unwrap() ^= 0x01;
    let mut s = b"junk!!!".to_vec(); // 7 bytes
    s.extend_from_slice(&good); // offset 7, 34 bytes
    s.extend_from_slice(&bad); // offset 41
    s.extend_from_slice(&good); // offset 53
    let mut dec = StreamDecoder::new();
    dec.push(&s);
    let got = drain(&mut dec);
    assert_eq!(got.len(), 3);
    assert!(got[0].is_ok() && got[2].is_ok());
    let err = got[1].clone().unwrap_err();
    assert!(matches!(err, FrameError::BadChecksum { offset: 41, message_id: 1, .. }), "{err:?}");
    assert!(err.to_string().contains("byte offset 41"), "{err}");
    assert_eq!(dec.stats().bad_checksums, 1);
}

#[test]
fn spurious_start_inside_noise_does_not_swallow_the_real_frame() {
    // "BR" with length 3 claims the next 13 bytes, which hold the start of a real frame
    let real = Message::GeneralRequest { requested_id: 1212 }.encode(0, 0).unwrap();
    let mut s = b"BR\x03\x00".to_vec();
    s.extend_from_slice(&real);
    let mut dec = StreamDecoder::new();
    dec.push(&s);
    let got = drain(&mut dec);
    assert!(matches!(got[0], Err(FrameError::BadChecksum { offset: 0, .. })), "{got:?}");
    assert_eq!(got[1].as_ref().unwrap(), &Frame::decode(&real).unwrap().0);
    assert_eq!(got.len(), 2);
}

#[test]
fn over_long_length_is_rejected_at_once() {
    let real = Message::Ack { acked_id: 2 }.encode(0, 0).unwrap();
    let mut s = b"xBR\xff\xff\x00\x00\x00\x00".to_vec();
    s.extend_from_slice(&real);
    let mut dec = StreamDecoder::new();
    dec.push(&s);
    let got = drain(&mut dec);
    assert_eq!(got[0], Err(FrameError::PayloadTooLong { offset: 1, len: 65_535, max: DEFAULT_MAX_PAYLOAD_LEN }));
    assert!(got[1].is_ok());
    assert_eq!(got.len(), 2);
}

#[test]
fn a_frame_fed_one_byte_at_a_time_appears_only_when_complete() {
    let bytes = Message::SetPingInterval { ping_interval_ms: 50 }.encode(0, 0).unwrap();
    let mut dec = StreamDecoder::new();
    for (i, b) in bytes.iter().enumerate() {
        dec.push(&[*b]);
        let got = dec.next_frame();
        assert_eq!(got.is_some(), i == bytes.len() - 1, "byte {i}");
    }
}

fn random_message(rng: &mut Rng) -> Message {
    let all = sample_messages();
    let mut m = all[(rng.next_u64() % all.len() as u64) as usize].clone();
    match &mut m {
        Message::Distance(d) => {
            d.distance_mm = rng.next_u64() as u32;
            d.ping_number = rng.next_u64() as u32;
        }
        Message::Unknown { message_id, payload } => {
            *message_id = 2000 + (rng.next_u64() % 1000) as u16;
            *payload = (0..rng.next_u64() % 64).map(|_| rng.next_u64() as u8).collect();
        }
        _ => {}
    }
    m
}

fn chunked(rng: &mut Rng, bytes: &[u8]) -> Vec<Result<Frame, FrameError>> {
    let mut dec = StreamDecoder::new();
    let mut out = Vec::new();
    let mut i = 0;
    while i < bytes.len() {
        let n = 1 + (rng.next_u64() % 40) as usize;
        let j = (i + n).min(bytes.len());
        dec.push(&bytes[i..j]);
        out.extend(drain(&mut dec));
        i = j;
    }
    out
}

#[test]
fn random_frames_in_random_chunks_decode_exactly() {
    let mut rng = Rng::new(0x5EED_0001, 0);
    for round in 0..200 {
        let msgs: Vec<Message> = (0..1 + rng.next_u64() % 20).map(|_| random_message(&mut rng)).collect();
        let mut stream = Vec::new();
        let mut garbage = 0u64;
        for m in &msgs {
            // garbage without 'B' between frames: must be skipped exactly
            let g = rng.next_u64() % 8;
            for _ in 0..g {
                let mut b = rng.next_u64() as u8;
                if b == b'B' {
                    b = 0;
                }
                stream.push(b);
            }
            garbage += g;
            m.to_frame(9, 8).encode_into(&mut stream).unwrap();
        }
        let got = chunked(&mut rng, &stream);
        let decoded: Vec<Message> = got.iter().map(|r| Message::from_frame(r.as_ref().unwrap()).unwrap()).collect();
        assert_eq!(decoded, msgs, "round {round}");
        let mut dec = StreamDecoder::new();
        dec.push(&stream);
        assert_eq!(drain(&mut dec).len(), msgs.len());
        assert_eq!(dec.stats().skipped_bytes, garbage, "round {round}");
    }
}

#[test]
fn chunking_never_changes_the_result_even_with_arbitrary_noise() {
    // reference: the whole stream pushed at once; the fast path: random chunks
    let mut rng = Rng::new(0x5EED_0002, 0);
    let mut recovered = 0;
    let mut sent = 0;
    for round in 0..200 {
        let mut stream = Vec::new();
        let mut frames = Vec::new();
        for _ in 0..1 + rng.next_u64() % 10 {
            for _ in 0..rng.next_u64() % 12 {
                // noise rich in start bytes
                let b = match rng.next_u64() % 4 {
                    0 => b'B',
                    1 => b'R',
                    _ => rng.next_u64() as u8,
                };
                stream.push(b);
            }
            let f = random_message(&mut rng).to_frame(1, 2);
            f.encode_into(&mut stream).unwrap();
            frames.push(f);
        }
        let mut whole = StreamDecoder::new();
        whole.push(&stream);
        let reference = drain(&mut whole);
        assert_eq!(chunked(&mut rng, &stream), reference, "round {round}");
        sent += frames.len();
        recovered += frames.iter().filter(|f| reference.iter().any(|r| r.as_ref() == Ok(f))).count();
    }
    // a spurious header may hold the last frame back until more bytes come; nothing else is lost
    assert!(recovered * 100 >= sent * 95, "recovered {recovered} of {sent}");
}
