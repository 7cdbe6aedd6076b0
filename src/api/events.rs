//! `GET /events`: the Server-Sent Events stream the web page lives on.

use super::Running;
use super::*;
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde_json::{json, Value};

/// Server-sent events. Every 50 ms: `state` (the vehicles, as `GET /vehicles`) and `world` (as
/// `GET /world`); as they happen: `mode` (`{"vehicle", "from", "to", "failsafe"}`), `failsafe`
/// (`{"vehicle", "failsafe", "mode"}`, when one fires) and `rejected` (a refused command:
/// `{"vehicle", "command", "status", "error", "message"}`).
pub(super) async fn events(State(st): State<Running>) -> Response {
    use crate::supervisor::machine::{Failsafe, Mode};
    use axum::response::sse::{Event, KeepAlive, Sse};
    use std::sync::atomic::Ordering;
    /// Counts the stream as open until it is dropped (the client went away or the daemon stops).
    pub(super) struct Open(std::sync::Arc<std::sync::atomic::AtomicUsize>);
    impl Drop for Open {
        fn drop(&mut self) {
            self.0.fetch_sub(1, Ordering::AcqRel);
        }
    }
    pub(super) struct Feed {
        st: Running,
        tick: tokio::time::Interval,
        notices: tokio::sync::broadcast::Receiver<Value>,
        last: Vec<(String, Mode, Option<Failsafe>)>,
        _open: Open,
    }
    if st.event_streams.fetch_add(1, Ordering::AcqRel) >= st.max_event_streams {
        st.event_streams.fetch_sub(1, Ordering::AcqRel);
        tracing::warn!(
            max = st.max_event_streams,
            "refusing an event stream: at [api] max_event_streams"
        );
        return ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "too_many_event_streams",
            format!(
                "at most {} event streams are served at once ([api] max_event_streams)",
                st.max_event_streams
            ),
        )
        .into_response();
    }
    let feed = Feed {
        notices: st.notices.subscribe(),
        tick: together(st.base, std::time::Duration::from_millis(50)),
        last: Vec::new(),
        _open: Open(st.event_streams.clone()),
        st,
    };
    let stream = futures_util::stream::unfold(feed, |mut f| async move {
        let mut events = Vec::new();
        tokio::select! {
            _ = f.st.stopping.cancelled() => return None,
            n = f.notices.recv() => match n {
                Ok(v) => events.push(Event::default().event("rejected").data(v.to_string())),
                Err(tokio::sync::broadcast::error::RecvError::Lagged(k)) => {
                    tracing::warn!(missed = k, "an SSE client fell behind on rejected-command events");
                }
                Err(tokio::sync::broadcast::error::RecvError::Closed) => return None,
            },
            _ = f.tick.tick() => {
                let fleet = fleet(&f.st);
                for (i, s) in fleet.statuses.iter().enumerate() {
                    // The list keeps its order: the vehicle's own place first.
                    let at = match f.last.get(i) {
                        Some((n, _, _)) if **n == *s.name => Some(i),
                        _ => f.last.iter().position(|(n, _, _)| **n == *s.name),
                    };
                    match at.and_then(|k| f.last.get_mut(k)) {
                        Some((_, m, fs)) => {
                            if *m != s.mode {
                                events.push(Event::default().event("mode").data(
                                    json!({"vehicle": &*s.name, "from": *m, "to": s.mode, "failsafe": s.failsafe}).to_string(),
                                ));
                                *m = s.mode;
                            }
                            if *fs != s.failsafe {
                                if s.failsafe.is_some() {
                                    events.push(Event::default().event("failsafe").data(
                                        json!({"vehicle": &*s.name, "failsafe": s.failsafe, "mode": s.mode}).to_string(),
                                    ));
                                }
                                *fs = s.failsafe;
                            }
                        }
                        None => f.last.push((s.name.to_string(), s.mode, s.failsafe)),
                    }
                }
                // The list as `GET /vehicles` sends it, shared with the other streams (they tick
                // together) and with requests for the same status.
                events.push(Event::default().event("state").data(std::str::from_utf8(&fleet.json).unwrap_or("[]")));
                // Straight to text (no `Value` tree in between: 500 bodies, 20 times a second),
                // shared with the streams of the same tick.
                events.push(Event::default().event("world").data(
                    std::str::from_utf8(&world_json(&f.st)).unwrap_or("null"),
                ));
            }
        }
        Some((
            futures_util::stream::iter(events.into_iter().map(Ok::<_, std::convert::Infallible>)),
            f,
        ))
    });
    use futures_util::StreamExt as _;
    Sse::new(stream.flatten())
        .keep_alive(KeepAlive::default())
        .into_response()
}

/// A 50 ms tick on the grid every stream shares (multiples of `period` since the daemon's base
/// instant), so that the streams open at once make the vehicles' list once per tick between
/// them, not once each; a stream that falls behind skips ticks rather than bursting them.
fn together(base: tokio::time::Instant, period: std::time::Duration) -> tokio::time::Interval {
    let since = base.elapsed().as_nanos();
    let p = period.as_nanos().max(1);
    let next = u64::try_from((since / p + 1) * p).unwrap_or(u64::MAX);
    let mut tick = tokio::time::interval_at(base + std::time::Duration::from_nanos(next), period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    tick
}

#[cfg(test)]
mod tests {
    #[tokio::test]
    async fn streams_opened_at_different_times_tick_together() {
        let period = std::time::Duration::from_millis(50);
        let base = tokio::time::Instant::now() - std::time::Duration::from_millis(130);
        let mut a = super::together(base, period);
        std::thread::sleep(std::time::Duration::from_millis(3));
        let mut b = super::together(base, period);
        // On the grid since the base instant (150 ms), not at once as `interval` would.
        let (ta, tb) = (a.tick().await, b.tick().await);
        assert_eq!(ta, tb);
        assert_eq!(ta - base, 3 * period);
        assert_eq!(a.tick().await - base, 4 * period);
    }
}
