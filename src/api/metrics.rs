//! `GET /metrics`: Prometheus text exposition of the vehicles, the loop, the API and the mocap.

use super::Running;
use super::*;
use axum::extract::State;
use axum::response::IntoResponse;

/// Prometheus text exposition of the vehicles and the mocap source.
pub(super) async fn metrics(State(st): State<Running>) -> impl IntoResponse {
    let mut out = String::new();
    write_vehicle_metrics(&mut out, &st);
    write_loop_metrics(&mut out, &st);
    write_api_metrics(&mut out, &st);
    write_mocap_metrics(&mut out, &st);
    (
        [(
            axum::http::header::CONTENT_TYPE,
            "text/plain; version=0.0.4",
        )],
        out,
    )
}

/// Per vehicle: armed, link, mocap age (the vehicle's own reports).
pub(super) fn write_vehicle_metrics(out: &mut String, st: &Running) {
    use std::fmt::Write as _;
    let _ = writeln!(out, "# TYPE fieldpilot_vehicle_armed gauge");
    for s in statuses(st).iter() {
        let l = format!("vehicle=\"{}\"", s.name);
        let _ = writeln!(out, "fieldpilot_vehicle_armed{{{l}}} {}", u8::from(s.armed));
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_link_connected{{{l}}} {}",
            u8::from(s.connected)
        );
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_link_loss_percent{{{l}}} {}",
            s.loss_pct
        );
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_link_foreign_messages_total{{{l}}} {}",
            s.foreign_messages
        );
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_link_spoofed_messages_total{{{l}}} {}",
            s.spoofed_messages
        );
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_link_garbage_bytes_total{{{l}}} {}",
            s.garbage_bytes
        );
        let _ = writeln!(
            out,
            "fieldpilot_vehicle_mode{{{l},mode=\"{}\"}} 1",
            serde_json::to_value(s.mode)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default()
        );
        if let Some(a) = s.mocap_age_s {
            let _ = writeln!(out, "fieldpilot_vehicle_mocap_age_seconds{{{l}}} {a}");
        }
    }
}

/// The loop: period, jitter, clock lateness, step work, flight-log drops, mocap → setpoint.
pub(super) fn write_loop_metrics(out: &mut String, st: &Running) {
    use std::fmt::Write as _;
    let sup = &st.supervisor;
    let summary = |out: &mut String, name: &str, labels: &str, s: crate::timing::Summary| {
        let sep = if labels.is_empty() { "" } else { "," };
        for (q, v) in [("0.5", s.p50), ("0.99", s.p99), ("1", s.max)] {
            let _ = writeln!(out, "{name}{{{labels}{sep}quantile=\"{q}\"}} {v}");
        }
        let _ = writeln!(out, "{name}_count{{{labels}}} {}", s.count);
        let _ = writeln!(out, "{name}_max_ever{{{labels}}} {}", s.max_ever);
    };
    let _ = writeln!(out, "# TYPE fieldpilot_tick_jitter_seconds summary");
    let _ = writeln!(out, "fieldpilot_tick_period_seconds {}", sup.period_s);
    summary(
        out,
        "fieldpilot_tick_jitter_seconds",
        "",
        sup.tick_jitter.summary(),
    );
    let _ = writeln!(out, "# TYPE fieldpilot_tick_clock_lateness_seconds summary");
    summary(
        out,
        "fieldpilot_tick_clock_lateness_seconds",
        "",
        sup.clock_lateness.summary(),
    );
    let _ = writeln!(out, "# TYPE fieldpilot_tick_busy_seconds summary");
    summary(
        out,
        "fieldpilot_tick_busy_seconds",
        "",
        sup.tick_busy.summary(),
    );
    if let Some(logs) = &sup.logs {
        let _ = writeln!(out, "# TYPE fieldpilot_flight_log_dropped_total counter");
        let _ = writeln!(
            out,
            "fieldpilot_flight_log_dropped_total {}",
            logs.dropped.load(std::sync::atomic::Ordering::Relaxed)
        );
    }
    let _ = writeln!(out, "# TYPE fieldpilot_mocap_to_setpoint_seconds summary");
    for (name, l) in &sup.latency {
        summary(
            out,
            "fieldpilot_mocap_to_setpoint_seconds",
            &format!("vehicle=\"{name}\""),
            l.summary(),
        );
    }
}

/// The API: rejected commands, refused requests and connections, open event streams.
pub(super) fn write_api_metrics(out: &mut String, st: &Running) {
    use std::fmt::Write as _;
    if let Ok(m) = st.rejections.lock() {
        let _ = writeln!(out, "# TYPE fieldpilot_api_rejected_commands_total counter");
        for (code, n) in m.iter() {
            let _ = writeln!(
                out,
                "fieldpilot_api_rejected_commands_total{{error=\"{code}\"}} {n}"
            );
        }
    }
    if let Ok(m) = st.guard.refused.lock() {
        let _ = writeln!(out, "# TYPE fieldpilot_api_refused_requests_total counter");
        for (reason, n) in m.iter() {
            let _ = writeln!(
                out,
                "fieldpilot_api_refused_requests_total{{reason=\"{reason}\"}} {n}"
            );
        }
    }
    let _ = writeln!(
        out,
        "fieldpilot_api_refused_connections_total {}",
        st.guard
            .over_limit
            .load(std::sync::atomic::Ordering::Relaxed)
    );
    let _ = writeln!(
        out,
        "fieldpilot_api_event_streams {}",
        st.event_streams.load(std::sync::atomic::Ordering::Relaxed)
    );
}

/// The mocap source: frames, rate, latency, restarts, drops, rejections by reason.
pub(super) fn write_mocap_metrics(out: &mut String, st: &Running) {
    use std::fmt::Write as _;
    let w = st.world.borrow();
    let _ = writeln!(out, "# TYPE fieldpilot_mocap_frames_total counter");
    let _ = writeln!(out, "fieldpilot_mocap_frames_total {}", w.stats.frames);
    let _ = writeln!(out, "fieldpilot_mocap_rate_hz {}", w.stats.rate_hz);
    if let Some(l) = w.stats.latency_s {
        let _ = writeln!(out, "fieldpilot_mocap_latency_seconds {l}");
    }
    let _ = writeln!(
        out,
        "fieldpilot_mocap_decode_errors_total {}",
        w.stats.decode_errors
    );
    let _ = writeln!(
        out,
        "fieldpilot_mocap_foreign_datagrams_total {}",
        w.stats.foreign_datagrams
    );
    let _ = writeln!(
        out,
        "fieldpilot_mocap_dropped_frames_total {}",
        w.stats.dropped_frames
    );
    for (reason, n) in &w.stats.rejected {
        let r = serde_json::to_value(reason)
            .ok()
            .and_then(|v| v.as_str().map(str::to_string))
            .unwrap_or_default();
        let _ = writeln!(out, "fieldpilot_mocap_rejected_total{{reason=\"{r}\"}} {n}");
    }
}
