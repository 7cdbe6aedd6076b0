//! A pose's capture time on fieldpilot's clock, from the source's own timestamps. **Pure**: time
//! enters as arguments.
//!
//! QTM stamps each frame with its capture time (µs since the measurement started) and VRPN each
//! report with the server's clock, neither on fieldpilot's clock, and neither says how long the
//! frame took to reach us. What they do give is how frames were *spaced* when captured: a frame
//! that arrived late (QTM's output thread preempted on its Windows PC, a retransmitted TCP
//! segment, a switch's queue) arrived later than its timestamp says it should. So the offset
//! between the two clocks is taken from the frames that came fastest: for each frame,
//! `arrival − timestamp`, and its minimum over the last two seconds is the fastest path
//! ([`Clock::captured`]); a frame's capture time is then `timestamp + that minimum`, its arrival
//! less the delay it had beyond the fastest frame's. The constant part of the delay (exposure,
//! processing, the wire) stays unknown, as it was with the arrival alone; what is removed is the
//! jitter, which is what `EKF2_EV_DELAY` cannot model. NatNet reports its exposure → transmit
//! latency and stamps its transmit on Motive's clock: there the same judges the network's
//! delay alone, from the transmit timestamps, and the latency reaches back to the exposure.
//!
//! Believed only when the source's clock is believable: a timestamp that does not advance, or
//! advances at a rate more than 2000 ppm from fieldpilot's clock over the window (a sender that
//! writes `t = 0`, or its frame count at the wrong rate), or a correction larger than
//! [`MAX_CORRECTION_S`], gives the arrival instead; a step of the source's clock (back in time,
//! or a second or more at once: a new QTM measurement, a restarted server, a clock set) starts
//! the window again.

/// The window is this many blocks of [`BLOCK_S`]: the minimum of each block is kept, so a
/// window costs a few numbers, not a sample list.
const BLOCKS: usize = 8;
/// One block of the window, s (eight: two seconds).
const BLOCK_S: f64 = 0.25;
/// A frame delayed by more than this beyond the fastest is timed at its arrival (and a clock
/// that would need more is not believed), s.
pub const MAX_CORRECTION_S: f64 = 0.05;
/// `arrival − timestamp` moving by more than this at once is a step of the source's clock, s.
const STEP_S: f64 = 1.0;
/// The source's clock may run this much faster or slower than fieldpilot's (a crystal is within
/// 100 ppm): the minimum of a window drifts by at most this × 2 s (4 ms).
const MAX_DRIFT: f64 = 2e-3;

#[derive(Clone, Copy, Debug, Default)]
struct Block {
    /// Arrival of the block's first frame, s.
    start_s: f64,
    /// The least `arrival − timestamp` of its frames, s.
    min_offset_s: f64,
}

/// One source's clock against fieldpilot's (see the module).
#[derive(Clone, Debug, Default)]
pub struct Clock {
    /// `blocks[..len]`, oldest first; the last is the block being filled. A fixed array: the
    /// mocap path allocates nothing per frame (`tests/alloc.rs`).
    blocks: [Block; BLOCKS],
    len: usize,
    last_timestamp_s: Option<f64>,
}

impl Clock {
    /// The capture time, on the arrival's clock, of a frame the source stamped `timestamp_s` (its
    /// own clock) that arrived at `arrival_s`: never later than the arrival, never earlier than
    /// the arrival less [`MAX_CORRECTION_S`]; `None` while the source's clock is not believed
    /// (the caller takes the arrival).
    pub fn captured(&mut self, timestamp_s: f64, arrival_s: f64) -> Option<f64> {
        if !timestamp_s.is_finite() || !arrival_s.is_finite() {
            return None;
        }
        let offset = arrival_s - timestamp_s;
        // Back in time: a restarted source. (The same time again is not: the bodies of one VRPN
        // frame, split between two reads, carry one time.)
        let back = self.last_timestamp_s.is_some_and(|t| timestamp_s < t);
        let stepped = self
            .min_offset()
            .is_some_and(|m| (offset - m).abs() > STEP_S);
        if back || stepped {
            self.len = 0;
        }
        self.last_timestamp_s = Some(timestamp_s);
        match self.len.checked_sub(1).map(|i| &mut self.blocks[i]) {
            Some(b) if arrival_s - b.start_s < BLOCK_S => {
                b.min_offset_s = b.min_offset_s.min(offset);
            }
            _ => {
                if self.len == BLOCKS {
                    self.blocks.copy_within(1.., 0);
                    self.len -= 1;
                }
                self.blocks[self.len] = Block {
                    start_s: arrival_s,
                    min_offset_s: offset,
                };
                self.len += 1;
            }
        }
        let late = offset - self.min_offset()?;
        (self.steady() && late <= MAX_CORRECTION_S).then(|| arrival_s - late.max(0.0))
    }

    fn min_offset(&self) -> Option<f64> {
        self.blocks[..self.len]
            .iter()
            .map(|b| b.min_offset_s)
            .min_by(f64::total_cmp)
    }

    /// The window holds at least two whole blocks, and the fastest path of its oldest and of its
    /// newest whole block agree to within the drift a clock may have between them: the source's
    /// clock runs at fieldpilot's rate.
    fn steady(&self) -> bool {
        let n = self.len;
        if n < 3 {
            return false;
        }
        let (first, last) = (self.blocks[0], self.blocks[n - 2]);
        let span = (last.start_s - first.start_s).max(BLOCK_S);
        (last.min_offset_s - first.min_offset_s).abs() <= MAX_DRIFT * span + 1e-4
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The capture time, or the arrival while the clock is not believed (as the world takes it).
    fn at(c: &mut Clock, timestamp_s: f64, arrival_s: f64) -> f64 {
        c.captured(timestamp_s, arrival_s).unwrap_or(arrival_s)
    }

    /// Frames at `hz` for `secs`, the source's clock `offset` s behind and `ppm` fast; every
    /// `late_every`-th frame arrives `late` s after the others. (timestamp, arrival, capture on
    /// the arrival's clock).
    fn frames(hz: f64, secs: f64, ppm: f64, late_every: usize, late: f64) -> Vec<(f64, f64, f64)> {
        let (offset, path) = (1234.5, 0.004);
        (0..(hz * secs) as usize)
            .map(|i| {
                let capture = 10.0 + i as f64 / hz;
                let ts = (capture - offset) * (1.0 + ppm * 1e-6);
                let extra = if late_every > 0 && i % late_every == late_every - 1 {
                    late
                } else {
                    0.0
                };
                (ts, capture + path + extra, capture)
            })
            .collect()
    }

    #[test]
    fn a_late_frame_is_timed_as_the_fastest_frames_came() {
        let mut c = Clock::default();
        let mut worst = 0.0f64;
        for (i, (ts, arrival, capture)) in frames(100.0, 5.0, 0.0, 7, 0.012).into_iter().enumerate()
        {
            let got = at(&mut c, ts, arrival);
            assert!(got <= arrival && got >= arrival - MAX_CORRECTION_S);
            if i >= 100 {
                // After a second: every frame (the late ones too) is its capture plus the
                // fastest path (4 ms), to within rounding.
                worst = worst.max((got - (capture + 0.004)).abs());
            }
        }
        assert!(worst < 1e-6, "{worst}");
    }

    #[test]
    fn until_the_clock_is_known_frames_are_timed_at_their_arrival() {
        let mut c = Clock::default();
        let f = frames(100.0, 0.4, 0.0, 3, 0.012);
        for (ts, arrival, _) in f {
            assert_eq!(c.captured(ts, arrival), None);
        }
    }

    #[test]
    fn a_clock_a_hundred_ppm_off_is_followed() {
        let mut c = Clock::default();
        for ppm in [100.0, -100.0] {
            let mut worst = 0.0f64;
            for (i, (ts, arrival, capture)) in
                frames(120.0, 6.0, ppm, 5, 0.02).into_iter().enumerate()
            {
                let got = at(&mut c, ts, arrival);
                if i >= 240 {
                    worst = worst.max((got - (capture + 0.004)).abs());
                }
            }
            // The window's minimum lags the drift by at most 100 ppm × 2 s.
            assert!(worst < 0.0003, "{ppm} ppm: {worst}");
        }
    }

    #[test]
    fn a_timestamp_that_does_not_keep_time_gives_the_arrival() {
        // A sender that writes t = 0 (or the same t) every time.
        let mut c = Clock::default();
        for i in 0..500 {
            let arrival = 5.0 + f64::from(i) * 0.01;
            assert_eq!(c.captured(0.0, arrival), None);
        }
        // Its frame count at 100 Hz while it really sends at 120 Hz: 17 % slow.
        let mut c = Clock::default();
        for i in 0..600 {
            let arrival = 5.0 + f64::from(i) / 120.0;
            assert_eq!(at(&mut c, f64::from(i) / 100.0, arrival), arrival);
        }
        // Its frame count at 120 Hz while it really sends at 100 Hz: each frame seems later
        // than the last, by 1.7 ms more each time.
        let mut c = Clock::default();
        for i in 0..600 {
            let arrival = 5.0 + f64::from(i) / 100.0;
            assert_eq!(c.captured(f64::from(i) / 120.0, arrival), None);
        }
        // The same time twice (one VRPN frame's bodies split between two reads) is the same
        // capture, not a restart: the second, later, is timed as the first.
        let mut c = Clock::default();
        for (ts, arrival, _) in frames(100.0, 2.0, 0.0, 0, 0.0) {
            let _ = c.captured(ts, arrival);
        }
        let (ts, arrival) = (10.0 + 2.0 - 1234.5, 10.0 + 2.0 + 0.004);
        let near = |got: Option<f64>| got.is_some_and(|g| (g - arrival).abs() < 1e-9);
        assert!(near(c.captured(ts, arrival)));
        assert!(near(c.captured(ts, arrival + 0.001)));
        // Not finite.
        assert_eq!(c.captured(f64::NAN, 7.0), None);
    }

    #[test]
    fn a_step_of_the_source_clock_starts_again() {
        let mut c = Clock::default();
        for (ts, arrival, _) in frames(100.0, 3.0, 0.0, 0, 0.0) {
            let _ = c.captured(ts, arrival);
        }
        // A new QTM measurement: its timestamps start from 0 again; a delayed first frame is
        // not timed by the old clock (which would put it 1245 s in the past).
        let arrival = 13.1;
        assert_eq!(c.captured(0.0, arrival), None);
        let mut last = 0.0;
        for i in 1..400 {
            let (ts, arrival) = (f64::from(i) * 0.01, 13.1 + f64::from(i) * 0.01);
            last = at(&mut c, ts, arrival);
            assert!(last <= arrival && last >= arrival - MAX_CORRECTION_S);
        }
        assert!((last - (13.1 + 3.99)).abs() < 1e-6, "{last}");
    }

    #[test]
    fn a_frame_later_than_the_bound_is_timed_at_its_arrival() {
        let mut c = Clock::default();
        for (ts, arrival, _) in frames(100.0, 3.0, 0.0, 0, 0.0) {
            let _ = c.captured(ts, arrival);
        }
        // 3.0 s into the stream, 200 ms late (a stall): believed as its arrival.
        let (ts, arrival) = (10.0 + 3.0 - 1234.5, 10.0 + 3.0 + 0.004 + 0.2);
        assert_eq!(c.captured(ts, arrival), None);
    }
}
