//! `GET /events`: the Server-Sent Events stream the web page lives on.

use super::Running;
use super::*;
use axum::extract::State;
use axum::response::{IntoResponse, Response};
use serde_json::{json, Value};

/// Server-sent events. Every 50 ms: `state` (the vehicles, as `GET /vehicles`) and `world` (as
/// `GET /world`); as they happen: `mode` (`{"vehicle", "from", "to", "failsafe"}`), `failsafe`
/// (`{"vehicle", "failsafe", "mode"}`, when one fires) and `rejected` (a refused command:
/// `{"vehicle", "command", "status", "error", "message"}`).
pub(super) async fn events(State(st): State<Running>) -> Response {
    use crate::supervisor::machine::{Failsafe, Mode};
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
        return ApiError::retry_after(
            "too_many_event_streams",
            format!(
                "at most {} event streams are served at once ([api] max_event_streams)",
                st.max_event_streams
            ),
            1,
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
                Ok(v) => events.push(event("rejected", &v)),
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
                                events.push(event("mode", &json!({"vehicle": &*s.name, "from": *m, "to": s.mode, "failsafe": s.failsafe})));
                                *m = s.mode;
                            }
                            if *fs != s.failsafe {
                                if s.failsafe.is_some() {
                                    events.push(event("failsafe", &json!({"vehicle": &*s.name, "failsafe": s.failsafe, "mode": s.mode})));
                                }
                                *fs = s.failsafe;
                            }
                        }
                        None => f.last.push((s.name.to_string(), s.mode, s.failsafe)),
                    }
                }
                // The list as `GET /vehicles` sends it and the world as `GET /world` does,
                // framed once and shared with the other streams (they tick together) and with
                // the requests of the same moment: a stream sends them without a copy.
                events.push(Ok(fleet.event));
                events.push(Ok(world_json(&f.st).0));
            }
        }
        Some((futures_util::stream::iter(events), f))
    });
    use futures_util::StreamExt as _;
    // The events are framed here (`EventBuf`), so the body is their bytes as they are; the
    // 50 ms tick keeps the stream alive (no keep-alive comments needed).
    (
        [
            (axum::http::header::CONTENT_TYPE, "text/event-stream"),
            (axum::http::header::CACHE_CONTROL, "no-cache"),
        ],
        axum::body::Body::from_stream(stream.flatten()),
    )
        .into_response()
}

/// One Server-Sent Event being written: `event: NAME`, then its data — compact JSON, which has
/// no line breaks (serde_json escapes them inside strings), so one `data:` line — then the
/// blank line that ends it.
pub(super) struct EventBuf {
    buf: Vec<u8>,
    start: usize,
}

impl EventBuf {
    pub(super) fn new(name: &str, capacity: usize) -> EventBuf {
        let mut buf = Vec::with_capacity(capacity.max(name.len() + 16));
        buf.extend_from_slice(b"event: ");
        buf.extend_from_slice(name.as_bytes());
        buf.extend_from_slice(b"\ndata: ");
        let start = buf.len();
        EventBuf { buf, start }
    }

    /// Where the data (one line of compact JSON) is written.
    pub(super) fn data(&mut self) -> &mut Vec<u8> {
        &mut self.buf
    }

    /// The data written so far replaced by `data` (a serializer that failed midway).
    pub(super) fn replace_data(&mut self, data: &[u8]) {
        self.buf.truncate(self.start);
        self.buf.extend_from_slice(data);
    }

    /// The whole event, and its data: a slice of the same buffer.
    pub(super) fn finish(mut self) -> (Bytes, Bytes) {
        let end = self.buf.len();
        self.buf.extend_from_slice(b"\n\n");
        let all = Bytes::from(self.buf);
        let data = all.slice(self.start..end);
        (all, data)
    }
}

/// A small event (`mode`, `failsafe`, `rejected`) framed at once.
fn event(name: &str, v: &Value) -> Result<Bytes, std::convert::Infallible> {
    let mut ev = EventBuf::new(name, 256);
    if serde_json::to_writer(ev.data(), v).is_err() {
        ev.replace_data(b"null");
    }
    Ok(ev.finish().0)
}

/// A 50 ms tick on the grid every stream shares (multiples of `period` since the daemon's base
/// instant), so that the streams open at once make the vehicles' list once per tick between
/// them, not once each; a stream that falls behind skips ticks rather than bursting them.
fn together(base: tokio::time::Instant, period: std::time::Duration) -> tokio::time::Interval {
    let since = base.elapsed().as_nanos();
    let p = period.as_nanos().max(1);
    // Past the clock's range (centuries up): from now, off the grid, rather than a panic.
    let start = u64::try_from((since / p + 1) * p)
        .ok()
        .and_then(|n| base.checked_add(std::time::Duration::from_nanos(n)))
        .unwrap_or_else(tokio::time::Instant::now);
    let mut tick = tokio::time::interval_at(start, period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    tick
}

#[cfg(test)]
mod tests {
    #[test]
    fn an_event_is_one_data_line_of_json_even_when_its_strings_hold_line_breaks() {
        let v = serde_json::json!({"vehicle": "a\nb\r\nc", "to": "landed"});
        let ev = super::event("mode", &v).unwrap();
        let text = std::str::from_utf8(&ev).unwrap();
        assert_eq!(text.matches('\n').count(), 3, "{text:?}");
        let data = text
            .strip_prefix("event: mode\ndata: ")
            .and_then(|t| t.strip_suffix("\n\n"))
            .unwrap();
        assert_eq!(serde_json::from_str::<serde_json::Value>(data).unwrap(), v);
        let (all, data) = super::EventBuf::new("state", 0).finish();
        assert_eq!(
            (&all[..], &data[..]),
            (&b"event: state\ndata: \n\n"[..], &b""[..])
        );
    }

    #[tokio::test]
    async fn streams_opened_at_different_times_tick_together() {
        // A long period, so that a loaded machine cannot push the second stream's start past
        // the first grid point (190 ms of margin).
        let period = std::time::Duration::from_millis(200);
        let base = tokio::time::Instant::now() - std::time::Duration::from_millis(10);
        let mut a = super::together(base, period);
        std::thread::sleep(std::time::Duration::from_millis(3));
        let mut b = super::together(base, period);
        // On the grid since the base instant (200 ms), not at once as `interval` would.
        let (ta, tb) = (a.tick().await, b.tick().await);
        assert_eq!(ta, tb);
        assert_eq!(ta - base, period);
        assert_eq!(a.tick().await - base, 2 * period);
    }
}
