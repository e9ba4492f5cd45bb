//! The timing of both state machines, [`LinkCore`] (our side) and [`SubEmulator`] (the vehicle's),
//! driven with explicit times instead of a wall clock: the rates, retry spacing, heartbeat-loss
//! detection and failsafes that the UDP, TCP, serial and pymavlink tests exercise over real
//! sockets, proved here exactly and independently of how busy the machine is.
//!
//! The callers are polled the way the threaded drivers poll them (the `Vehicle` ticker every
//! 10 ms, the serve loop every 2 ms), also with random lateness, because a loaded machine wakes
//! them late: the schedules must keep their average rate then, so that the counts and ratios
//! the real-time tests assert hold under load too.

use cavepi_core::messages::ManualControl;
use cavepi_mavlink::dialect::{
    MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavResult, MavState, MavType, COMMAND_ACK_DATA, COMMAND_LONG_DATA,
    HEARTBEAT_DATA, MANUAL_CONTROL_DATA,
};
use cavepi_mavlink::{
    Command, CommandOutcome, DisarmReason, EmulatorConfig, EmulatorEvent, LinkConfig, LinkCore, LinkEvent, SubEmulator,
    SubMode, SubState,
};

/// Poll times from `t0` to `t1`: every `tick_s` plus a uniformly random lateness in
/// `[0, late_s)` (a fixed-seed generator, so every run sees the same times).
fn poll_times(t0: f64, t1: f64, tick_s: f64, late_s: f64, seed: u64) -> Vec<f64> {
    let mut state = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
    let mut out = Vec::new();
    let mut t = t0;
    while t < t1 {
        out.push(t);
        state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
        let u = (state >> 11) as f64 / (1u64 << 53) as f64;
        t += tick_s + late_s * u;
    }
    out
}

/// What a core sent, with the time of the poll that returned it.
type Sent = Vec<(f64, MavMessage)>;

fn sub_heartbeat(armed: bool) -> MavMessage {
    let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: SubMode::Manual.custom_mode(),
        mavtype: MavType::MAV_TYPE_SUBMARINE,
        autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode,
        system_status: MavState::MAV_STATE_STANDBY,
        mavlink_version: 3,
    })
}

fn gcs_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        ..HEARTBEAT_DATA::default()
    })
}

fn is_heartbeat(m: &MavMessage) -> bool {
    matches!(m, MavMessage::HEARTBEAT(_))
}

fn is_manual(m: &MavMessage) -> bool {
    matches!(m, MavMessage::MANUAL_CONTROL(_))
}

/// How many of `sent` (time, message) pairs that `what` accepts lie strictly between `a` and `b`.
fn count_between(sent: &[(f64, MavMessage)], a: f64, b: f64, what: impl Fn(&MavMessage) -> bool) -> usize {
    sent.iter().filter(|(t, m)| *t > a && *t < b && what(m)).count()
}

fn times(sent: &[(f64, MavMessage)], what: impl Fn(&MavMessage) -> bool) -> Vec<f64> {
    sent.iter().filter(|(_, m)| what(m)).map(|p| p.0).collect()
}

/// Polls `core` at `polls`, feeding it the vehicle's heartbeat once a second from `hb_from_s`
/// on; returns what it sent, with the poll times.
fn run_link(core: &mut LinkCore, polls: &[f64], hb_from_s: f64) -> Sent {
    let vehicle = SubEmulator::new(EmulatorConfig::default()).header();
    let mut next_hb = hb_from_s;
    let mut sent = Vec::new();
    for &t in polls {
        if t >= next_hb {
            core.handle(t, &vehicle, &sub_heartbeat(false));
            next_hb += 1.0;
        }
        sent.extend(core.poll(t).into_iter().map(|m| (t, m)));
    }
    sent
}

#[test]
fn link_sends_heartbeat_at_1hz_and_manual_control_at_20hz_also_when_polled_late() {
    // On time (the ticker's 10 ms), and up to 35 ms late on every poll.
    for (late_s, seed) in [(0.0, 1), (0.035, 2), (0.035, 3)] {
        let mut core = LinkCore::new(LinkConfig::default());
        let polls = poll_times(0.0, 20.0, 0.01, late_s, seed);
        let max_gap = polls.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
        core.set_manual(ManualControl { x: 190, y: 0, z: 450, r: -120 }, 0);
        let sent = run_link(&mut core, &polls, 0.0);

        // HEARTBEAT: due at 0, 1, ..., 19 s, each sent at the first poll at or after it.
        let hb = times(&sent, is_heartbeat);
        assert_eq!(hb.len(), 20, "late {late_s}: {hb:?}");
        for (k, t) in hb.iter().enumerate() {
            assert!(*t >= k as f64 && *t <= k as f64 + max_gap, "late {late_s}: heartbeat {k} at {t}");
        }
        // MANUAL_CONTROL from the vehicle's first heartbeat on: 20 per second, with the setpoint.
        let mc: Vec<&MavMessage> = sent.iter().map(|p| &p.1).filter(|m| is_manual(m)).collect();
        assert!((399..=401).contains(&mc.len()), "late {late_s}: {} MANUAL_CONTROL in 20 s", mc.len());
        let MavMessage::MANUAL_CONTROL(first) = mc[0] else { unreachable!() };
        assert_eq!((first.x, first.y, first.z, first.r, first.target), (190, 0, 450, -120, 1));
        // The ratio the pymavlink test checks on the wire: 20 MANUAL_CONTROL per heartbeat period.
        for w in hb.windows(2) {
            let n = count_between(&sent, w[0], w[1], is_manual);
            assert!((19..=21).contains(&n), "late {late_s}: {n} MANUAL_CONTROL between heartbeats at {w:?}");
        }
    }
    // Polled slower than the MANUAL_CONTROL period: one per poll, never a burst to catch up.
    let mut core = LinkCore::new(LinkConfig::default());
    let sent = run_link(&mut core, &poll_times(0.0, 10.0, 0.12, 0.0, 4), 0.0);
    let mut per_poll = std::collections::BTreeMap::new();
    for (t, m) in &sent {
        if is_manual(m) {
            *per_poll.entry(t.to_bits()).or_insert(0) += 1;
        }
    }
    assert!(per_poll.values().all(|n| *n == 1), "{per_poll:?}");
    assert_eq!(times(&sent, is_heartbeat).len(), 10);
}

#[test]
fn link_starts_manual_control_only_once_the_vehicle_is_known() {
    let mut core = LinkCore::new(LinkConfig::default());
    let sent = run_link(&mut core, &poll_times(0.0, 3.0, 0.01, 0.0, 5), 1.5);
    let mc = times(&sent, is_manual);
    assert!(mc[0] >= 1.5 && mc[0] < 1.52, "{mc:?}");
    assert_eq!(times(&sent, is_heartbeat).len(), 3, "our heartbeat runs from the start");
}

/// Runs `core` at `polls` against a vehicle that answers every COMMAND_LONG after the first
/// `ignore` with ACCEPTED, `reply_s` later (at the next poll at or after that). Returns the
/// (time, confirmation) of every COMMAND_LONG and all that was sent.
fn run_commands(core: &mut LinkCore, polls: &[f64], mut ignore: usize, reply_s: f64) -> (Vec<(f64, u8)>, Sent) {
    let vehicle = SubEmulator::new(EmulatorConfig::default()).header();
    let mut pending: Vec<(f64, MavCmd)> = Vec::new();
    let mut tries = Vec::new();
    let mut sent = Vec::new();
    for &t in polls {
        for (due, cmd) in std::mem::take(&mut pending) {
            if t >= due {
                core.handle(
                    t,
                    &vehicle,
                    &MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command: cmd, result: MavResult::MAV_RESULT_ACCEPTED }),
                );
            } else {
                pending.push((due, cmd));
            }
        }
        for m in core.poll(t) {
            if let MavMessage::COMMAND_LONG(COMMAND_LONG_DATA { command, confirmation, .. }) = &m {
                tries.push((t, *confirmation));
                if ignore > 0 {
                    ignore -= 1;
                } else {
                    pending.push((t + reply_s, *command));
                }
            }
            sent.push((t, m));
        }
    }
    (tries, sent)
}

fn done_at(events: &[LinkEvent]) -> Option<(CommandOutcome, f64)> {
    events.iter().find_map(|e| match e {
        LinkEvent::CommandDone { outcome, t_s, .. } => Some((*outcome, *t_s)),
        _ => None,
    })
}

#[test]
fn commands_are_retried_after_the_command_timeout_and_given_up_after_the_tries() {
    // As the pymavlink retry test: 0.3 s per try, 3 tries, the vehicle answers only the third.
    let cfg = LinkConfig { command_timeout_s: 0.3, command_tries: 3, ..LinkConfig::default() };
    for (late_s, seed) in [(0.0, 6), (0.02, 7)] {
        let polls = poll_times(0.0, 3.0, 0.01, late_s, seed);
        let max_gap = polls.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max);
        let mut core = LinkCore::new(cfg.clone());
        core.handle(0.0, &SubEmulator::new(EmulatorConfig::default()).header(), &sub_heartbeat(false));
        let t_req = 0.5;
        let (before, after): (Vec<f64>, Vec<f64>) = polls.iter().partition(|t| **t < t_req);
        let (mut tries, mut sent) = run_commands(&mut core, &before, 0, 0.005);
        let id = core.request(Command::Arm(true));
        let (t2, s2) = run_commands(&mut core, &after, 2, 0.005);
        tries.extend(t2);
        sent.extend(s2);
        assert_eq!(tries.iter().map(|p| p.1).collect::<Vec<_>>(), vec![0, 1, 2], "late {late_s}: {tries:?}");
        for w in tries.windows(2) {
            let gap = w[1].0 - w[0].0;
            assert!(gap >= 0.3 && gap <= 0.3 + max_gap, "late {late_s}: retry after {gap} s");
            // What the pymavlink test counts: the MANUAL_CONTROL sent between two tries.
            let n = count_between(&sent, w[0].0, w[1].0, is_manual);
            assert!((5..=7).contains(&n), "late {late_s}: {n} MANUAL_CONTROL between tries {w:?}");
        }
        let (outcome, t_done) = done_at(&core.take_events()).unwrap();
        assert_eq!(outcome, CommandOutcome::Accepted);
        let took = t_done - t_req;
        assert!(took >= 0.6 && took <= 0.6 + 4.0 * max_gap, "late {late_s}: accepted {took} s after the request");
        assert_eq!(core.outcome(id), Some(CommandOutcome::Accepted));
    }
    // Nobody answers: NoAck after the third try's timeout, 0.9 s after the first try.
    let mut core = LinkCore::new(cfg);
    core.handle(0.0, &SubEmulator::new(EmulatorConfig::default()).header(), &sub_heartbeat(false));
    let id = core.request(Command::Arm(true));
    let (tries, _) = run_commands(&mut core, &poll_times(0.0, 3.0, 0.01, 0.0, 8), usize::MAX, 0.0);
    assert_eq!(tries.len(), 3, "{tries:?}");
    let (outcome, t_done) = done_at(&core.take_events()).unwrap();
    assert_eq!(outcome, CommandOutcome::NoAck { tries: 3 });
    assert!((0.9..0.92).contains(&t_done), "gave up at {t_done}");
    assert_eq!(core.outcome(id), Some(CommandOutcome::NoAck { tries: 3 }));
}

#[test]
fn heartbeat_loss_is_noticed_at_the_first_poll_after_the_timeout() {
    // As the pymavlink loss test: one vehicle heartbeat, then silence; timeout 1 s.
    let cfg = LinkConfig { heartbeat_timeout_s: 1.0, ..LinkConfig::default() };
    for (late_s, seed) in [(0.0, 9), (0.03, 10)] {
        let mut core = LinkCore::new(cfg.clone());
        let vehicle = SubEmulator::new(EmulatorConfig::default()).header();
        core.handle(0.003, &vehicle, &sub_heartbeat(false));
        core.take_events();
        let polls = poll_times(0.0, 3.0, 0.01, late_s, seed);
        let mut lost = Vec::new();
        for &t in &polls {
            core.poll(t);
            lost.extend(core.take_events().into_iter().filter(|e| matches!(e, LinkEvent::HeartbeatLost { .. })));
        }
        assert_eq!(lost.len(), 1, "reported once: {lost:?}");
        let LinkEvent::HeartbeatLost { last_heard_s, t_s } = lost[0] else { unreachable!() };
        assert_eq!(last_heard_s, 0.003);
        let first_after = polls.iter().copied().find(|t| t - 0.003 > 1.0).unwrap();
        assert_eq!(t_s, first_after, "late {late_s}");
        assert!(core.telemetry().heartbeat_lost);
        core.handle(3.5, &vehicle, &sub_heartbeat(false));
        let ev = core.take_events();
        assert!(ev.iter().any(|e| matches!(e, LinkEvent::HeartbeatRegained { .. })), "{ev:?}");
        assert!(!core.telemetry().heartbeat_lost);
    }
}

/// Polls `emu` at `polls`, feeding it the GCS heartbeat once a second and MANUAL_CONTROL every
/// 50 ms while `mc(t)`; returns what it sent and when the last MANUAL_CONTROL went in.
fn run_emulator(emu: &mut SubEmulator, polls: &[f64], mc: impl Fn(f64) -> bool) -> (Sent, Option<f64>) {
    let gcs = LinkCore::new(LinkConfig::default()).header();
    let state = SubState::at_depth(0.4);
    let mut next_hb = polls[0];
    let mut next_mc = polls[0];
    let mut sent = Vec::new();
    let mut last_mc = None;
    for &t in polls {
        if t >= next_hb {
            emu.handle(t, &gcs, &gcs_heartbeat());
            next_hb += 1.0;
        }
        if t >= next_mc {
            if mc(t) {
                let m = MANUAL_CONTROL_DATA { x: 0, y: 0, z: 200, r: 500, buttons: 0, target: 1 };
                emu.handle(t, &gcs, &MavMessage::MANUAL_CONTROL(m));
                last_mc = Some(t);
            }
            next_mc += 0.05;
        }
        sent.extend(emu.poll(t, &state).into_iter().map(|m| (t, m)));
    }
    (sent, last_mc)
}

#[test]
fn emulator_streams_attitude_at_10hz_and_heartbeat_at_1hz_also_when_served_late() {
    for (late_s, seed) in [(0.0, 11), (0.02, 12), (0.08, 13)] {
        let mut emu = SubEmulator::new(EmulatorConfig { pilot_timeout_s: None, ..EmulatorConfig::default() });
        let (sent, _) = run_emulator(&mut emu, &poll_times(0.0, 10.0, 0.002, late_s, seed), |_| false);
        let hb = times(&sent, is_heartbeat);
        assert_eq!(hb.len(), 10, "late {late_s}");
        let att = times(&sent, |m| matches!(m, MavMessage::ATTITUDE(_)));
        assert!((99..=101).contains(&att.len()), "late {late_s}: {} ATTITUDE in 10 s", att.len());
        // The ratio the pymavlink GCS test counts on the wire: 10 ATTITUDE per heartbeat period.
        for w in hb.windows(2) {
            let n = count_between(&sent, w[0], w[1], |m| matches!(m, MavMessage::ATTITUDE(_)));
            assert!((9..=11).contains(&n), "late {late_s}: {n} ATTITUDE between heartbeats at {w:?}");
        }
    }
}

#[test]
fn pilot_failsafe_disarms_3s_after_the_last_manual_control_and_the_next_heartbeat_shows_it() {
    // As the pymavlink GCS test: armed, sticks at 20 Hz for 1.5 s, then only GCS heartbeats.
    for (late_s, seed) in [(0.0, 14), (0.01, 15)] {
        let mut emu = SubEmulator::new(EmulatorConfig::default());
        let gcs = LinkCore::new(LinkConfig::default()).header();
        let arm = COMMAND_LONG_DATA {
            param1: 1.0,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: 1,
            target_component: 1,
            ..COMMAND_LONG_DATA::default()
        };
        emu.handle(0.5, &gcs, &MavMessage::COMMAND_LONG(arm));
        let polls = poll_times(0.5, 10.0, 0.002, late_s, seed);
        let (sent, last_mc) = run_emulator(&mut emu, &polls, |t| (1.0..2.5).contains(&t));
        let last_mc = last_mc.unwrap();
        assert!((last_mc - emu.pilot_input().unwrap().t_s()).abs() < 0.0006, "{last_mc}");
        let ev = emu.take_events();
        let disarms: Vec<(DisarmReason, f64)> = ev
            .iter()
            .filter_map(|e| if let EmulatorEvent::Disarmed { reason, t_s } = e { Some((*reason, *t_s)) } else { None })
            .collect();
        assert_eq!(disarms.len(), 1, "{ev:?}");
        let (reason, t_disarm) = disarms[0];
        assert_eq!(reason, DisarmReason::PilotTimeout);
        // At the first poll more than 3 s after the last MANUAL_CONTROL.
        let first_after = polls.iter().copied().find(|t| *t - last_mc > 3.0).unwrap();
        assert_eq!(t_disarm, first_after, "late {late_s}: last stick input at {last_mc}");
        // The GCS learns it from the next heartbeat: three armed heartbeats after the last stick
        // input, then a disarmed one, 3 to 4 s after the sticks stopped.
        let hb: Vec<(f64, bool)> = sent
            .iter()
            .filter_map(|(t, m)| match m {
                MavMessage::HEARTBEAT(h) => Some((*t, h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED))),
                _ => None,
            })
            .collect();
        let armed_after: Vec<f64> = hb.iter().filter(|(t, armed)| *t > last_mc && *armed).map(|p| p.0).collect();
        assert_eq!(armed_after.len(), 3, "late {late_s}: {hb:?}");
        let seen = hb.iter().find(|(t, armed)| *t > last_mc && !*armed).unwrap().0;
        assert!(seen >= t_disarm && seen - last_mc < 4.0 + late_s + 0.002, "late {late_s}: disarm seen at {seen}");
    }
}

/// Our link and the emulator wired to each other in memory, both polled every 10 ms: the path
/// of the loopback test, with the vehicle going away and coming back.
#[test]
fn link_against_the_emulator_in_memory_loss_regain_and_a_bounded_command() {
    let cfg = LinkConfig { heartbeat_timeout_s: 1.0, ..LinkConfig::default() };
    let tick = 0.01;
    let mut link = LinkCore::new(cfg.clone());
    let mut emu = Some(SubEmulator::new(EmulatorConfig::default()));
    let emu_header = SubEmulator::new(EmulatorConfig::default()).header();
    let link_header = link.header();
    let state = SubState::at_depth(0.5);
    let (stop_s, request_s, back_s) = (2.35, 4.0, 4.5);
    let mut id = None;
    let mut events = Vec::new();
    for k in 0..800 {
        let t = k as f64 * tick;
        if (t - stop_s).abs() < tick / 2.0 {
            emu = None;
        }
        if (t - back_s).abs() < tick / 2.0 {
            emu = Some(SubEmulator::new(EmulatorConfig::default()));
        }
        if (t - request_s).abs() < tick / 2.0 {
            id = Some(link.request(Command::Arm(true)));
        }
        if let Some(e) = emu.as_mut() {
            for m in e.poll(t, &state) {
                link.handle(t, &emu_header, &m);
            }
        }
        for m in link.poll(t) {
            if let Some(e) = emu.as_mut() {
                for reply in e.handle(t, &link_header, &m) {
                    link.handle(t, &emu_header, &reply);
                }
            }
        }
        events.extend(link.take_events());
    }
    let lost: Vec<(f64, f64)> = events
        .iter()
        .filter_map(|e| match e {
            LinkEvent::HeartbeatLost { last_heard_s, t_s } => Some((*last_heard_s, *t_s)),
            _ => None,
        })
        .collect();
    assert_eq!(lost.len(), 1, "{events:?}");
    let (last_heard, t_lost) = lost[0];
    // The last heartbeat was heard before the vehicle stopped, at most one period before; the loss
    // is noticed at the first poll after the timeout.
    assert!(last_heard < stop_s && last_heard > stop_s - 1.0 - tick, "{last_heard}");
    assert!(t_lost - last_heard > 1.0 && t_lost - last_heard <= 1.0 + tick + 1e-9, "{t_lost}");
    assert!(t_lost > stop_s && t_lost <= stop_s + 1.0 + tick + 1e-9);
    let regained = events.iter().find_map(|e| match e {
        LinkEvent::HeartbeatRegained { t_s, .. } => Some(*t_s),
        _ => None,
    });
    assert!(regained.is_some_and(|t| (t - back_s).abs() < tick / 2.0), "{regained:?}");
    // The command asked for while the vehicle was gone: its first try is lost, the retry one
    // command timeout later is accepted by the vehicle that came back.
    let (outcome, t_done) = done_at(&events).unwrap();
    assert_eq!(outcome, CommandOutcome::Accepted);
    assert!((t_done - request_s - cfg.command_timeout_s).abs() < 1.5 * tick, "accepted at {t_done}");
    assert_eq!(link.outcome(id.unwrap()), Some(CommandOutcome::Accepted));
}
