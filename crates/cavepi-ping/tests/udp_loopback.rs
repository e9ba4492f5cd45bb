//! The emulator and the driver over real sockets on 127.0.0.1 (and a Unix socket pair), plus
//! the emulator's state machine and the confidence gate. Every wait is bounded.

use cavepi_core::messages::SonarReading;
use cavepi_ping::{
    ids, serve_stream, ClientError, ConfidenceGate, EmulatorConfig, Frame, Message, Ping1dEmulator, PingClient,
    SequenceSource, ServeStats, StreamTransport, UdpEmulator,
};
use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const TIMEOUT: Duration = Duration::from_millis(1000);

struct Server {
    addr: std::net::SocketAddr,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<std::io::Result<ServeStats>>>,
}

impl Server {
    fn start(readings: Vec<(u32, u8)>, cfg: EmulatorConfig) -> Self {
        let server = UdpEmulator::bind("127.0.0.1:0", cfg).unwrap();
        let addr = server.local_addr().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::spawn(move || server.run(SequenceSource::new(readings), &flag));
        Self { addr, stop, handle: Some(handle) }
    }

    fn finish(mut self) -> ServeStats {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.take().unwrap().join().unwrap().unwrap()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

#[test]
fn client_reads_the_served_sequence_over_udp() {
    let seq = vec![(1500, 95), (2750, 40), (100_000, 100), (0, 0)];
    let server = Server::start(seq.clone(), EmulatorConfig::default());
    let mut client = PingClient::connect_udp(server.addr, TIMEOUT).unwrap();
    match client.request(ids::PROTOCOL_VERSION).unwrap() {
        Message::ProtocolVersion(v) => assert_eq!((v.major, v.minor, v.patch), (1, 0, 0)),
        other => panic!("{other:?}"),
    }
    for (i, &(mm, pct)) in seq.iter().enumerate() {
        let d = client.distance().unwrap();
        assert_eq!((d.distance_mm, d.confidence_pct), (mm, u16::from(pct)));
        assert_eq!(d.ping_number, i as u32 + 1);
        assert_eq!((d.scan_start_mm, d.scan_length_mm), (300, 100_000));
    }
    // the sequence is exhausted: the last reading repeats
    assert_eq!(client.distance_simple().unwrap(), (0, 0));
    let r = client.read_sonar(4.25).unwrap();
    assert_eq!(r, SonarReading { t_s: 4.25, distance_mm: 0, confidence_pct: 0 });
    // unsupported: a nack, reported as an error value
    match client.request(ids::PROFILE) {
        Err(ClientError::Nack { nacked_id, .. }) => assert_eq!(nacked_id, ids::PROFILE),
        other => panic!("{other:?}"),
    }
    let stats = server.finish();
    assert_eq!(stats.frames_in, 8);
    assert_eq!(stats.frames_out, 8);
}

#[test]
fn continuous_mode_streams_distance_at_the_ping_interval() {
    let seq: Vec<(u32, u8)> = (1..=1000).map(|i| (i * 10, 99)).collect();
    let server = Server::start(seq, EmulatorConfig::default());
    let mut client = PingClient::connect_udp(server.addr, TIMEOUT).unwrap();
    client.set_ping_interval(20).unwrap();
    match client.request(ids::GENERAL_INFO).unwrap() {
        Message::GeneralInfo(g) => assert_eq!(g.ping_interval_ms, 20),
        other => panic!("{other:?}"),
    }
    let t0 = Instant::now();
    client.start_continuous(ids::DISTANCE).unwrap();
    for k in 1..=10u32 {
        let d = client.next_distance().unwrap();
        assert_eq!(d.ping_number, k);
        assert_eq!(d.distance_mm, k * 10);
    }
    // 10 pings at 20 ms: the first at once, the tenth no sooner than 180 ms
    let dt = t0.elapsed();
    assert!(dt >= Duration::from_millis(175), "{dt:?}");
    client.stop_continuous(ids::DISTANCE).unwrap();
    // after the stop, at most the pings already in flight arrive, then silence
    client.set_timeout(Duration::from_millis(150));
    let mut late = 0;
    loop {
        match client.next_message() {
            Ok(Message::Distance(_)) => {
                late += 1;
                assert!(late < 5, "still streaming after continuous_stop");
            }
            Ok(_) => {}
            Err(e) => {
                assert!(e.is_timeout(), "{e}");
                break;
            }
        }
    }
    server.finish();
}

#[test]
fn a_silent_device_is_a_timeout_value() {
    // a bound socket that never answers
    let silent = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut client = PingClient::connect_udp(silent.local_addr().unwrap(), Duration::from_millis(120)).unwrap();
    let t0 = Instant::now();
    let err = client.distance().unwrap_err();
    let dt = t0.elapsed();
    assert!(err.is_timeout(), "{err}");
    assert!(matches!(err, ClientError::Timeout { waiting_for: Some(1212), waited_ms } if waited_ms >= 120));
    assert!(dt >= Duration::from_millis(120) && dt < Duration::from_millis(1000), "{dt:?}");
    // the request did go out, as a general_request for 1212
    let mut buf = [0u8; 64];
    silent.set_read_timeout(Some(TIMEOUT)).unwrap();
    let n = silent.recv(&mut buf).unwrap();
    let (f, _) = Frame::decode(&buf[..n]).unwrap();
    assert_eq!(Message::from_frame(&f).unwrap(), Message::GeneralRequest { requested_id: 1212 });
}

#[test]
fn client_skips_corrupt_datagrams_and_still_gets_its_reply() {
    // a hand-rolled device: answers with garbage, a bad-checksum frame, then the real reply
    let dev = UdpSocket::bind("127.0.0.1:0").unwrap();
    dev.set_read_timeout(Some(TIMEOUT)).unwrap();
    let addr = dev.local_addr().unwrap();
    let t = std::thread::spawn(move || {
        let mut buf = [0u8; 64];
        let (_, peer) = dev.recv_from(&mut buf).unwrap();
        let reply = Message::DistanceSimple { distance_mm: 777, confidence_pct: 91 }.encode(0, 0).unwrap();
        let mut bad = reply.clone();
        bad[9] ^= 0xFF;
        dev.send_to(b"\x01\x02garbage", peer).unwrap();
        dev.send_to(&bad, peer).unwrap();
        dev.send_to(&reply, peer).unwrap();
    });
    let mut client = PingClient::connect_udp(addr, TIMEOUT).unwrap();
    assert_eq!(client.distance_simple().unwrap(), (777, 91));
    assert_eq!(client.decoder_stats().bad_checksums, 1);
    t.join().unwrap();
}

#[test]
fn emulator_and_client_over_a_byte_stream() {
    use std::os::unix::net::UnixStream;
    let (dev_end, host_end) = UnixStream::pair().unwrap();
    dev_end.set_read_timeout(Some(Duration::from_millis(5))).unwrap();
    host_end.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let seq = SequenceSource::new(vec![(1200, 92), (1300, 12)]);
    let t = std::thread::spawn(move || serve_stream(dev_end, EmulatorConfig::default(), seq, &flag));
    let mut client = PingClient::new(StreamTransport::new(host_end), TIMEOUT);
    let mut gate = ConfidenceGate::default();
    let a = gate.update(client.read_sonar(1.0).unwrap());
    let b = gate.update(client.read_sonar(2.0).unwrap());
    assert!(a.accepted && !b.accepted);
    assert_eq!(b.current, Some(SonarReading { t_s: 1.0, distance_mm: 1200, confidence_pct: 92 }));
    stop.store(true, Ordering::Relaxed);
    let stats = t.join().unwrap().unwrap();
    assert_eq!((stats.frames_in, stats.frames_out), (2, 2));
}

#[test]
fn emulator_answers_legacy_requests_and_nacks_garbage_payloads() {
    let mut emu = Ping1dEmulator::new(EmulatorConfig { device_id: 7, ..EmulatorConfig::default() });
    let mut src = SequenceSource::new(vec![(5000, 93)]);
    // brping's legacyRequest: id 1212, empty payload, from device 0
    let out = emu.handle_frame(&Frame::new(ids::DISTANCE, vec![]), &mut src);
    assert_eq!(out.len(), 1);
    assert_eq!((out[0].src_device_id, out[0].dst_device_id), (7, 0));
    match Message::from_frame(&out[0]).unwrap() {
        Message::Distance(d) => assert_eq!((d.distance_mm, d.confidence_pct, d.ping_number), (5000, 93, 1)),
        other => panic!("{other:?}"),
    }
    // a general_request with a 1-byte payload: nack, no panic, no reading consumed
    let out = emu.handle_frame(&Frame::new(ids::GENERAL_REQUEST, vec![1]), &mut src);
    assert!(matches!(Message::from_frame(&out[0]).unwrap(), Message::Nack { nacked_id: 6, .. }));
    assert_eq!(src.served(), 1);
    // streaming is driven by the caller's clock
    assert!(emu.stream_due(0, &mut src).is_none());
    emu.handle_frame(&Message::ContinuousStart { id: ids::DISTANCE }.to_frame(0, 0), &mut src);
    assert!(emu.stream_due(1000, &mut src).is_some());
    assert!(emu.stream_due(1099, &mut src).is_none());
    assert!(emu.stream_due(1100, &mut src).is_some());
    assert_eq!(emu.ping_number(), 3);
}

#[test]
fn gate_keeps_the_last_good_reading_below_90_percent() {
    let r = |t_s: f64, d: u32, c: u8| SonarReading { t_s, distance_mm: d, confidence_pct: c };
    let mut gate = ConfidenceGate::default();
    assert_eq!(gate.min_confidence_pct(), 90);
    let o = gate.update(r(0.0, 900, 89));
    assert!(!o.accepted && o.current.is_none());
    let o = gate.update(r(0.1, 1000, 90)); // exactly the threshold: accepted
    assert!(o.accepted);
    assert_eq!(o.current, Some(r(0.1, 1000, 90)));
    for (i, c) in [0u8, 50, 89].into_iter().enumerate() {
        let o = gate.update(r(0.2 + i as f64, 5 + i as u32, c));
        assert!(!o.accepted);
        assert_eq!(o.current, Some(r(0.1, 1000, 90)));
    }
    let o = gate.update(r(9.0, 1200, 100));
    assert_eq!(o.current, Some(r(9.0, 1200, 100)));
    assert_eq!((gate.accepted_count(), gate.rejected_count()), (2, 4));
}

#[test]
fn confidence_above_100_is_an_error_not_a_reading() {
    let d = cavepi_ping::Distance { confidence_pct: 101, ..Default::default() };
    assert!(d.to_sonar_reading(0.0).is_err());
    let d = cavepi_ping::Distance { confidence_pct: 100, distance_mm: 3, ..Default::default() };
    assert_eq!(d.to_sonar_reading(1.5).unwrap(), SonarReading { t_s: 1.5, distance_mm: 3, confidence_pct: 100 });
}
