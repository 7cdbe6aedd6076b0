//! `GET /metrics`: Prometheus text exposition of the vehicles, the loop, the API and the mocap.

use super::Running;
use super::*;
use axum::extract::State;
use axum::response::IntoResponse;

/// The Prometheus text format's rules, kept in one place: every family's `# HELP` and `# TYPE`
/// lines come right before all of its samples, and a family appears once (the samples of every
/// vehicle together). Values and label values are fieldpilot's own (vehicle names are letters,
/// digits, `-` and `_`; reasons and codes are fixed words), so nothing needs escaping.
struct Exposition {
    out: String,
}

impl Exposition {
    fn family(&mut self, name: &str, kind: &str, help: &str) {
        use std::fmt::Write as _;
        let _ = writeln!(self.out, "# HELP {name} {help}");
        let _ = writeln!(self.out, "# TYPE {name} {kind}");
    }

    fn sample(&mut self, name: &str, labels: &str, value: impl std::fmt::Display) {
        use std::fmt::Write as _;
        if labels.is_empty() {
            let _ = writeln!(self.out, "{name} {value}");
        } else {
            let _ = writeln!(self.out, "{name}{{{labels}}} {value}");
        }
    }

    /// A one-sample family.
    fn single(&mut self, name: &str, kind: &str, help: &str, value: impl std::fmt::Display) {
        self.family(name, kind, help);
        self.sample(name, "", value);
    }

    /// A summary family (p50, p99 and the window's max as quantiles 0.5, 0.99 and 1, and the
    /// count since start) over `series` (labels, summary), then `<name>_max_ever`, the largest
    /// since start, as a gauge family of its own.
    fn summaries(&mut self, name: &str, help: &str, series: &[(String, crate::timing::Summary)]) {
        self.family(name, "summary", help);
        for (labels, s) in series {
            let sep = if labels.is_empty() { "" } else { "," };
            for (q, v) in [("0.5", s.p50), ("0.99", s.p99), ("1", s.max)] {
                self.sample(name, &format!("{labels}{sep}quantile=\"{q}\""), v);
            }
            self.sample(&format!("{name}_count"), labels, s.count);
        }
        let max_ever = format!("{name}_max_ever");
        self.family(
            &max_ever,
            "gauge",
            &format!("the largest {name} since start"),
        );
        for (labels, s) in series {
            self.sample(&max_ever, labels, s.max_ever);
        }
    }
}

/// Prometheus text exposition of the vehicles, the loop, the API and the mocap.
pub(super) async fn metrics(State(st): State<Running>) -> impl IntoResponse {
    let mut x = Exposition { out: String::new() };
    write_vehicle_metrics(&mut x, &st);
    write_loop_metrics(&mut x, &st);
    write_api_metrics(&mut x, &st);
    write_ros2_metrics(&mut x, &st);
    write_mocap_metrics(&mut x, &st);
    (
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4",
        )],
        x.out,
    )
}

/// Per vehicle: armed, link, mocap age (the vehicle's own reports).
fn write_vehicle_metrics(x: &mut Exposition, st: &Running) {
    let all = statuses(st);
    let label = |s: &crate::supervisor::tick::VehicleStatus| format!("vehicle=\"{}\"", s.name);
    type Field = fn(&crate::supervisor::tick::VehicleStatus) -> String;
    let families: [(&str, &str, &str, Field); 9] = [
        (
            "fieldpilot_vehicle_armed",
            "gauge",
            "1 while the vehicle's heartbeat says armed",
            |s| u8::from(s.armed).to_string(),
        ),
        (
            "fieldpilot_vehicle_link_connected",
            "gauge",
            "1 while the vehicle's heartbeat is within the link timeout",
            |s| u8::from(s.connected).to_string(),
        ),
        (
            "fieldpilot_vehicle_link_loss_percent",
            "gauge",
            "MAVLink sequence gaps, percent",
            |s| s.loss_pct.to_string(),
        ),
        (
            "fieldpilot_vehicle_link_foreign_messages_total",
            "counter",
            "MAVLink messages from other systems or addresses, ignored",
            |s| s.foreign_messages.to_string(),
        ),
        (
            "fieldpilot_vehicle_link_spoofed_messages_total",
            "counter",
            "MAVLink claiming the vehicle's system id from another address, ignored",
            |s| s.spoofed_messages.to_string(),
        ),
        (
            "fieldpilot_vehicle_link_for_other_stations_total",
            "counter",
            "The vehicle's command acks and TIMESYNCs addressed to another ground station, set aside",
            |s| s.for_other_stations.to_string(),
        ),
        (
            "fieldpilot_vehicle_link_other_components_total",
            "counter",
            "Messages of the vehicle's other components (companion computer, camera), ignored",
            |s| s.other_components.to_string(),
        ),
        (
            "fieldpilot_vehicle_link_same_id_stations_total",
            "counter",
            "Heartbeats of another ground station with fieldpilot's own MAVLink ids",
            |s| s.same_id_stations.to_string(),
        ),
        (
            "fieldpilot_vehicle_link_garbage_bytes_total",
            "counter",
            "bytes that were not MAVLink (or failed CRC or signature), ignored",
            |s| s.garbage_bytes.to_string(),
        ),
    ];
    for (name, kind, help, value) in families {
        x.family(name, kind, help);
        for s in all.iter() {
            x.sample(name, &label(s), value(s));
        }
    }
    x.family(
        "fieldpilot_vehicle_mode",
        "gauge",
        "1 for the supervisor's mode of the vehicle",
    );
    for s in all.iter() {
        let mode = serde_json::to_value(s.mode)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default();
        x.sample(
            "fieldpilot_vehicle_mode",
            &format!("{},mode=\"{mode}\"", label(s)),
            1,
        );
    }
    x.family(
        "fieldpilot_vehicle_mocap_age_seconds",
        "gauge",
        "age of the vehicle's newest mocap pose",
    );
    for s in all.iter() {
        if let Some(a) = s.mocap_age_s {
            x.sample("fieldpilot_vehicle_mocap_age_seconds", &label(s), a);
        }
    }
}

/// The session recording's state and counters.
fn write_record_metrics(x: &mut Exposition, st: &Running) {
    let Some(r) = &st.recorder else {
        return;
    };
    let rs = r.status();
    x.single(
        "fieldpilot_recording",
        "gauge",
        "1 while the session is recorded; 0 once a write failed (the flight goes on unrecorded) or the file is closed",
        u8::from(rs.state == crate::record::RecordState::Recording),
    );
    x.single(
        "fieldpilot_record_messages_total",
        "counter",
        "messages written to the session recording",
        rs.messages,
    );
    x.single(
        "fieldpilot_record_dropped_total",
        "counter",
        "records lost: the recording queue was full (the disk not keeping up), or the recording had stopped",
        rs.dropped,
    );
    x.single(
        "fieldpilot_record_bytes",
        "gauge",
        "bytes the session's recording files hold (at the last closed chunk)",
        rs.bytes,
    );
}

/// The loop: period, jitter, clock lateness, step work, flight-log drops, mocap → setpoint.
fn write_loop_metrics(x: &mut Exposition, st: &Running) {
    let sup = &st.supervisor;
    x.single(
        "fieldpilot_tick_period_seconds",
        "gauge",
        "the shortest control period, 1 / rate_hz",
        sup.period_s,
    );
    x.single(
        "fieldpilot_tick_step_interval_seconds",
        "gauge",
        "the interval the control steps run at now: the mocap's frame interval (a step on every frame), or the period when the mocap is faster than rate_hz",
        sup.step_interval_s(),
    );
    x.single(
        "fieldpilot_tick_step_threads",
        "gauge",
        "the threads the last control step ran its vehicles on (step_threads; 1: the loop thread)",
        sup.step_threads.load(std::sync::atomic::Ordering::Relaxed),
    );
    if let Some(age) = sup.step_age_s() {
        x.single(
            "fieldpilot_loop_step_age_seconds",
            "gauge",
            "since the control loop last finished a step (over 0.5 s: stalled, the links hold the vehicles, then land them)",
            age,
        );
    }
    x.single(
        "fieldpilot_tick_helper_vehicle_steps_total",
        "counter",
        "vehicle steps run by the loop thread's stepping threads (step_threads > 1), not by the loop thread",
        sup.helper_steps.load(std::sync::atomic::Ordering::Relaxed),
    );
    write_record_metrics(x, st);
    x.single(
        "fieldpilot_loop_realtime_priority",
        "gauge",
        "the loop thread's SCHED_FIFO priority (0: normal scheduling; realtime_priority unset or refused)",
        st.loop_realtime_priority,
    );
    let one = |s: crate::timing::Summary| vec![(String::new(), s)];
    x.summaries(
        "fieldpilot_tick_jitter_seconds",
        "|time between control steps − the period|, recent steps",
        &one(sup.tick_jitter.summary()),
    );
    x.summaries(
        "fieldpilot_tick_clock_lateness_seconds",
        "how late the deadline clock woke after its deadline, recent wake-ups",
        &one(sup.clock_lateness.summary()),
    );
    x.summaries(
        "fieldpilot_tick_busy_seconds",
        "work of one control step (every vehicle), recent steps",
        &one(sup.tick_busy.summary()),
    );
    x.summaries(
        "fieldpilot_tick_cpu_seconds",
        "the loop thread's CPU time in one control step (the work less the time it was preempted), one recent step in four",
        &one(sup.tick_cpu.summary()),
    );
    if let Some(logs) = &sup.logs {
        x.single(
            "fieldpilot_flight_log_dropped_total",
            "counter",
            "flight-log rows dropped because the writer fell behind",
            logs.dropped.load(std::sync::atomic::Ordering::Relaxed),
        );
    }
    let per_vehicle: Vec<_> = sup
        .latency
        .iter()
        .map(|(name, l)| (format!("vehicle=\"{name}\""), l.summary()))
        .collect();
    x.summaries(
        "fieldpilot_mocap_to_setpoint_seconds",
        "the first mocap frame a setpoint reflects (the frames a decimating loop skipped count), from its arrival at the socket (the kernel's stamp) to the setpoint sent, recent setpoints",
        &per_vehicle,
    );
}

/// The API: rejected commands, refused requests and connections, open event streams.
fn write_api_metrics(x: &mut Exposition, st: &Running) {
    if let Ok(m) = st.rejections.lock() {
        x.family(
            "fieldpilot_api_rejected_commands_total",
            "counter",
            "refused vehicle commands by error code",
        );
        for (code, n) in m.iter() {
            x.sample(
                "fieldpilot_api_rejected_commands_total",
                &format!("error=\"{code}\""),
                n,
            );
        }
    }
    if let Ok(m) = st.guard.refused.lock() {
        x.family(
            "fieldpilot_api_refused_requests_total",
            "counter",
            "requests refused by the Host, Origin and content-type checks, by reason",
        );
        for (reason, n) in m.iter() {
            x.sample(
                "fieldpilot_api_refused_requests_total",
                &format!("reason=\"{reason}\""),
                n,
            );
        }
    }
    x.single(
        "fieldpilot_api_refused_connections_total",
        "counter",
        "connections over max_connections, answered 503",
        st.guard
            .over_limit
            .load(std::sync::atomic::Ordering::Relaxed),
    );
    x.single(
        "fieldpilot_api_event_streams",
        "gauge",
        "open /events streams",
        st.event_streams.load(std::sync::atomic::Ordering::Relaxed),
    );
}

/// The ROS 2 node's counters (with `[ros2]` on).
fn write_ros2_metrics(x: &mut Exposition, st: &Running) {
    let Some(r) = &st.ros2 else {
        return;
    };
    let n = |a: &std::sync::atomic::AtomicU64| a.load(std::sync::atomic::Ordering::Relaxed);
    for (name, help, v) in [
        ("fieldpilot_ros2_published_total", "ROS 2 samples written, all topics", n(&r.published)),
        ("fieldpilot_ros2_publish_errors_total", "ROS 2 writes the DDS refused", n(&r.publish_errors)),
        ("fieldpilot_ros2_goals_total", "goals from ROS 2 handed to the supervisor", n(&r.goals)),
        (
            "fieldpilot_ros2_goals_refused_total",
            "goals from ROS 2 refused before the supervisor (another frame, not finite, out of range)",
            n(&r.goals_refused),
        ),
        (
            "fieldpilot_ros2_goals_superseded_total",
            "goals from ROS 2 replaced by a newer one before they were applied",
            n(&r.goals_superseded),
        ),
        ("fieldpilot_ros2_service_calls_total", "ROS 2 service calls answered", n(&r.service_calls)),
        ("fieldpilot_ros2_service_refused_total", "ROS 2 service calls answered with success false", n(&r.service_refused)),
    ] {
        x.single(name, "counter", help, v);
    }
}

/// The mocap source: frames, rate, latency, restarts, drops, rejections by reason.
fn write_mocap_metrics(x: &mut Exposition, st: &Running) {
    // A copy: the loop's mocap source writes the snapshot at the rig's rate.
    let w = st.world.borrow().stats.clone();
    x.single(
        "fieldpilot_mocap_frames_total",
        "counter",
        "mocap frames taken into the world",
        w.frames,
    );
    x.summaries(
        "fieldpilot_mocap_read_wait_seconds",
        "how long a mocap datagram (or VRPN's TCP read) waited in the daemon's socket before the loop's thread read it (the kernel's receive stamp to the read: the thread asleep, preempted or still stepping), recent reads",
        &[(String::new(), st.mocap_read_waits.summary())],
    );
    x.summaries(
        "fieldpilot_mocap_arrival_jitter_seconds",
        "how much later than the fastest frames of the last two seconds a mocap frame arrived, judged by the source's own timestamps (QTM, VRPN, fieldpilot-json: their capture times; NatNet: its transmit times) and taken out of the vision pose's capture time; frames whose source clock is believed only, recent frames",
        &[(String::new(), st.mocap_arrival_jitter.summary())],
    );
    x.single(
        "fieldpilot_mocap_rate_hz",
        "gauge",
        "mocap frame rate, smoothed",
        w.rate_hz,
    );
    if let Some(l) = w.latency_s {
        x.single(
            "fieldpilot_mocap_latency_seconds",
            "gauge",
            "the rig's own latency report",
            l,
        );
    }
    x.single(
        "fieldpilot_mocap_decode_errors_total",
        "counter",
        "undecodable mocap datagrams",
        w.decode_errors,
    );
    x.single(
        "fieldpilot_mocap_foreign_datagrams_total",
        "counter",
        "datagrams from senders that are not the mocap server, ignored",
        w.foreign_datagrams,
    );
    x.single(
        "fieldpilot_mocap_dropped_frames_total",
        "counter",
        "frame numbers skipped by the source",
        w.dropped_frames,
    );
    x.family(
        "fieldpilot_mocap_rejected_total",
        "counter",
        "body samples refused, by reason",
    );
    for (reason, n) in &w.rejected {
        let r = serde_json::to_value(reason)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default();
        x.sample(
            "fieldpilot_mocap_rejected_total",
            &format!("reason=\"{r}\""),
            n,
        );
    }
}
