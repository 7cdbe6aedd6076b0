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
//! the operator (`link.clock_offset_s`, `link.timesync_rtt_ms`). **Pure** but for [`now_ns`] and
//! a warning when the vehicle's clock jumps.

use std::sync::OnceLock;
use std::time::Instant;

static BASE: OnceLock<Instant> = OnceLock::new();

/// fieldpilot's clock for TIMESYNC and vision stamps: ns since the process first asked
/// (monotonic).
pub fn now_ns() -> i64 {
    // The base first: read after it, the first reading is not before it (which would be 0).
    let base = base();
    since(base, Instant::now())
}

/// An instant on that clock (0 for instants before its base).
pub fn instant_ns(i: Instant) -> i64 {
    since(base(), i)
}

fn base() -> Instant {
    *BASE.get_or_init(Instant::now)
}

fn since(base: Instant, i: Instant) -> i64 {
    i.checked_duration_since(base)
        .map_or(0, |d| d.as_nanos().min(i64::MAX as u128) as i64)
}

/// Round trips longer than this say nothing useful about the offset (PX4 uses 10 ms too).
pub const MAX_RTT_NS: i64 = 10_000_000;

/// Our questions whose answers are still taken: the last few (one a second), so an answer that
/// is late by a question or two still counts, and nothing else does.
const OUTSTANDING: usize = 4;

/// A sample this far from the estimate is not noise but a jump of the other clock (a vehicle
/// rebooted behind a link too short to be lost, a clock set); PX4's `Timesync` uses the same
/// 100 ms (`MAX_DEVIATION_SAMPLE`).
const MAX_DEVIATION_NS: f64 = 100e6;
/// ... and after more than this many in a row, the estimate restarts from them (PX4:
/// `MAX_CONSECUTIVE_HIGH_DEVIATION`, "Time jump detected. Resetting time synchroniser.").
const MAX_CONSECUTIVE_DEVIATIONS: u32 = 5;

/// The other side's clock as learnt from our requests: offset (theirs − ours) and round trip.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct ClockEstimate {
    /// Their clock − ours, ns (smoothed).
    pub offset_ns: Option<f64>,
    /// The last accepted round trip, ns.
    pub rtt_ns: Option<i64>,
    pub samples: u64,
    /// The `ts1` of our questions not answered yet (0: none), oldest replaced first.
    #[serde(skip)]
    asked: [i64; OUTSTANDING],
    /// Samples in a row beyond [`MAX_DEVIATION_NS`] of the estimate.
    #[serde(skip)]
    deviating: u32,
    /// Samples in the estimate since it (re)started (the first ten weigh more).
    #[serde(skip)]
    settling: u32,
}

impl ClockEstimate {
    /// Notes a question we send with `ts1` (our clock, ns, > 0).
    pub fn asking(&mut self, ts1: i64) {
        self.asked.rotate_right(1);
        self.asked[0] = ts1;
    }

    /// Takes an answer to one of our requests (`ts1` = our send time, `tc1` = their clock at
    /// the answer) received at `now_ns`; false when it is not one: a `ts1` we did not ask with
    /// (another ground station's question answered, one already answered — a duplicate —, a
    /// forgery), a round trip too long to trust. As ArduPilot's `GCS_MAVLINK::handle_timesync`
    /// takes only the answer to its own last question.
    pub fn on_answer(&mut self, tc1: i64, ts1: i64, now_ns: i64) -> bool {
        let Some(k) = self.asked.iter().position(|&a| a != 0 && a == ts1) else {
            return false;
        };
        self.asked[k] = 0;
        let rtt = now_ns - ts1;
        if tc1 <= 0 || !(0..=MAX_RTT_NS).contains(&rtt) {
            return false;
        }
        // Their clock read halfway through the round trip.
        let sample = tc1 as f64 - (ts1 as f64 + rtt as f64 / 2.0);
        self.rtt_ns = Some(rtt);
        self.samples += 1;
        let Some(o) = self.offset_ns else {
            self.restart(sample);
            return true;
        };
        if (sample - o).abs() > MAX_DEVIATION_NS {
            // One is an outlier and leaves the estimate alone; more in a row are a new clock.
            self.deviating += 1;
            if self.deviating > MAX_CONSECUTIVE_DEVIATIONS {
                tracing::warn!(
                    from_s = o * 1e-9,
                    to_s = sample * 1e-9,
                    "the vehicle's clock jumped (a reboot?): TIMESYNC starts again"
                );
                self.restart(sample);
            }
            return true;
        }
        self.deviating = 0;
        // Fast at first, then smooth (the offset moves only by drift: ppm).
        let alpha = if self.settling < 10 { 0.5 } else { 0.1 };
        self.settling += 1;
        self.offset_ns = Some(o + alpha * (sample - o));
        true
    }

    /// The estimate starts from `sample`.
    fn restart(&mut self, sample: f64) {
        self.offset_ns = Some(sample);
        self.deviating = 0;
        self.settling = 1;
    }
}

/// What a vehicle's request gets: our clock in `tc1`, its `ts1` echoed. `tc1` is at least 1:
/// 0 would make the answer a question (the clock reads 0 at its base).
pub fn answer(their_ts1: i64, now_ns: i64) -> (i64, i64) {
    (now_ns.max(1), their_ts1)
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
            c.asking(ts1);
            assert!(c.on_answer(tc1, ts1, ts1 + rtt));
        }
        assert!((c.offset_ns.unwrap() - offset as f64).abs() < 1.0);
        assert_eq!(c.rtt_ns, Some(2_000_000));
        // A round trip of 50 ms, an echo from the future, a zero tc1: refused.
        for (tc1, ts1, now) in [(offset, 1, 50_000_001), (offset, 10, 5), (0, 3, 1000)] {
            c.asking(ts1);
            assert!(!c.on_answer(tc1, ts1, now), "{tc1} {ts1} {now}");
        }
        assert_eq!(c.samples, 20);
    }

    #[test]
    fn a_jump_of_the_vehicles_clock_restarts_the_estimate_and_one_outlier_does_not() {
        let mut c = ClockEstimate::default();
        let rtt = 1_000_000;
        let mut k = 0i64;
        let mut answer = |c: &mut ClockEstimate, offset: i64| {
            k += 1;
            let ts1 = k * 1_000_000_000;
            c.asking(ts1);
            assert!(c.on_answer(ts1 + rtt / 2 + offset, ts1, ts1 + rtt));
        };
        for _ in 0..20 {
            answer(&mut c, 5_000_000_000);
        }
        let near = |c: &ClockEstimate, want: f64| (c.offset_ns.unwrap() - want).abs() < 1e3;
        assert!(near(&c, 5e9));
        // One answer 2 s off (a delayed or corrupted one): ignored.
        answer(&mut c, 7_000_000_000);
        answer(&mut c, 5_000_000_000);
        assert!(near(&c, 5e9), "{:?}", c.offset_ns);
        // The vehicle rebooted: its clock is 4.9 s behind from now on. Five are outliers still,
        // the sixth restarts the estimate there.
        for _ in 0..5 {
            answer(&mut c, 100_000_000);
            assert!(near(&c, 5e9), "{:?}", c.offset_ns);
        }
        answer(&mut c, 100_000_000);
        assert!(near(&c, 1e8), "{:?}", c.offset_ns);
        assert_eq!(c.samples, 28);
    }

    #[test]
    fn an_answer_is_never_a_question() {
        // At the clock's base it reads 0; tc1 = 0 would ask instead of answering.
        assert_eq!(answer(42, 0), (1, 42));
        assert_eq!(answer(42, 7), (7, 42));
    }

    #[test]
    fn only_answers_to_our_own_questions_are_taken() {
        let mut c = ClockEstimate::default();
        let (ts1, offset) = (7_000_000_000i64, 3_000_000_000i64);
        let answer_at = |ts1: i64| (ts1 + 500_000 + offset, ts1, ts1 + 1_000_000);
        // Nothing asked: an answer is someone else's (another ground station's question, a
        // router's) or forged, even with a plausible round trip.
        let (tc1, t, now) = answer_at(ts1);
        assert!(!c.on_answer(tc1, t, now));
        // Asked: taken once; the same answer again (a duplicated datagram) is not.
        c.asking(ts1);
        assert!(c.on_answer(tc1, t, now));
        assert!(!c.on_answer(tc1, t, now));
        assert_eq!(c.samples, 1);
        // An answer late by three more questions is still ours; one older is forgotten.
        let asked: Vec<i64> = (1..=5).map(|k| ts1 + k * 1_000_000_000).collect();
        for &a in &asked {
            c.asking(a);
        }
        let (tc1, t, _) = answer_at(asked[0]);
        assert!(!c.on_answer(tc1, t, t + 1_000_000), "forgotten");
        let (tc1, t, now) = answer_at(asked[1]);
        assert!(c.on_answer(tc1, t, now), "the oldest still held");
        assert_eq!(c.samples, 2);
        // A 0 `ts1` never matches the empty places.
        assert!(!c.on_answer(offset, 0, 1_000_000));
    }

    #[test]
    fn our_clock_is_monotonic_from_its_base() {
        let a = now_ns();
        let b = now_ns();
        assert!(b >= a && a >= 0);
        assert_eq!(answer(42, 7), (7, 42));
    }
}
