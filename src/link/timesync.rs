//! MAVLink TIMESYNC (the v1 protocol: `tc1` = 0 asks, the other side answers with its own clock
//! in `tc1` and the asker's `ts1` echoed), and the clock the vision stamps are in.
//!
//! **How the vehicle uses it** (PX4's `Timesync`, read in its source): PX4 asks, the ground
//! station answers with its clock, PX4 learns the offset *remote → its own*, and every
//! VISION_POSITION_ESTIMATE / ODOMETRY time stamp is converted with it
//! (`Timesync::sync_stamp(usec) = usec + offset` once converged; PX4's arrival time before). So
//! the stamps go out **in fieldpilot's clock** — the one its TIMESYNC answers give — and PX4 puts
//! them in its own: stamped with the capture time (NatNet's mid-exposure time where the rig
//! reports it, the other rigs' own capture stamps where their clock keeps time:
//! `crate::mocap::capture`), the pose is fused at the time it was taken, which is what `EKF2_EV_DELAY = 0`
//! assumes. ArduPilot answers TIMESYNC too and corrects offboard stamps itself
//! (`correct_offboard_timestamp_usec_to_ms`), which needs only that one clock be used throughout.
//!
//! fieldpilot also asks each vehicle (once a second) to know its offset and the round trip, for
//! the operator (`link.clock_offset_s`, `link.timesync_rtt_ms`). **Pure** but for [`now_ns`].

use std::sync::OnceLock;
use std::time::Instant;

static BASE: OnceLock<Instant> = OnceLock::new();

/// fieldpilot's clock for TIMESYNC and vision stamps: ns since the process first asked
/// (monotonic).
pub fn now_ns() -> i64 {
    instant_ns(Instant::now())
}

/// An instant on that clock (0 for instants before its base).
pub fn instant_ns(i: Instant) -> i64 {
    let base = *BASE.get_or_init(Instant::now);
    i.checked_duration_since(base)
        .map_or(0, |d| d.as_nanos().min(i64::MAX as u128) as i64)
}

/// Round trips longer than this say nothing useful about the offset (PX4 uses 10 ms too).
pub const MAX_RTT_NS: i64 = 10_000_000;

/// The other side's clock as learnt from our requests: offset (theirs − ours) and round trip.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct ClockEstimate {
    /// Their clock − ours, ns (smoothed).
    pub offset_ns: Option<f64>,
    /// The last accepted round trip, ns.
    pub rtt_ns: Option<i64>,
    pub samples: u64,
}

impl ClockEstimate {
    /// Takes an answer to one of our requests (`ts1` = our send time, `tc1` = their clock at
    /// the answer) received at `now_ns`; false when it is not one (a stale or foreign echo, a
    /// round trip too long to trust).
    pub fn on_answer(&mut self, tc1: i64, ts1: i64, now_ns: i64) -> bool {
        let rtt = now_ns - ts1;
        if tc1 <= 0 || !(0..=MAX_RTT_NS).contains(&rtt) {
            return false;
        }
        // Their clock read halfway through the round trip.
        let sample = tc1 as f64 - (ts1 as f64 + rtt as f64 / 2.0);
        self.offset_ns = Some(match self.offset_ns {
            // Fast at first, then smooth (the offset moves only by drift: ppm).
            Some(o) => {
                let alpha = if self.samples < 10 { 0.5 } else { 0.1 };
                o + alpha * (sample - o)
            }
            None => sample,
        });
        self.rtt_ns = Some(rtt);
        self.samples += 1;
        true
    }
}

/// What a vehicle's request gets: our clock in `tc1`, its `ts1` echoed.
pub fn answer(their_ts1: i64, now_ns: i64) -> (i64, i64) {
    (now_ns, their_ts1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_offset_is_learnt_from_symmetric_round_trips_and_bad_echoes_are_refused() {
        let mut c = ClockEstimate::default();
        let offset = 5_000_000_000i64; // theirs is 5 s ahead
        for k in 0..20 {
            let ts1 = 1_000_000_000 + k * 1_000_000_000;
            let rtt = 2_000_000; // 2 ms, 1 ms each way
            let tc1 = ts1 + rtt / 2 + offset;
            assert!(c.on_answer(tc1, ts1, ts1 + rtt));
        }
        assert!((c.offset_ns.unwrap() - offset as f64).abs() < 1.0);
        assert_eq!(c.rtt_ns, Some(2_000_000));
        // A round trip of 50 ms, an echo from the future, a zero tc1: refused.
        assert!(!c.on_answer(offset, 0, 50_000_000));
        assert!(!c.on_answer(offset, 10, 5));
        assert!(!c.on_answer(0, 0, 1000));
        assert_eq!(c.samples, 20);
    }

    #[test]
    fn our_clock_is_monotonic_from_its_base() {
        let a = now_ns();
        let b = now_ns();
        assert!(b >= a && a >= 0);
        assert_eq!(answer(42, 7), (7, 42));
    }
}
