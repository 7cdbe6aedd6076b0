//! Whatever TIMESYNC answers arrive — forged, duplicated, late, from another ground station's
//! questions, with any numbers in them — the link's estimate of the vehicle's clock takes only
//! answers to its own outstanding questions, each once, with a round trip it can trust, and
//! stays finite.

use fieldpilot::link::timesync::{ClockEstimate, MAX_RTT_NS};
use proptest::prelude::*;

/// One event on the link: we ask (at our clock `t`), or an answer arrives echoing the `k`-th
/// question asked so far (or an arbitrary `ts1`), with any `tc1`, after `rtt`.
#[derive(Clone, Debug)]
enum Event {
    Ask,
    Answer {
        echo: Option<usize>,
        ts1: i64,
        tc1: i64,
        rtt: i64,
    },
}

fn events() -> impl Strategy<Value = Vec<Event>> {
    let answer = (
        prop::option::of(0usize..12),
        any::<i64>(),
        prop_oneof![any::<i64>(), 1i64..10_000_000_000_000],
        prop_oneof![any::<i64>(), -1_000_000i64..20_000_000],
    )
        .prop_map(|(echo, ts1, tc1, rtt)| Event::Answer {
            echo,
            ts1,
            tc1,
            rtt,
        });
    prop::collection::vec(prop_oneof![Just(Event::Ask), answer], 0..60)
}

proptest! {
    #[test]
    fn only_our_outstanding_questions_answered_in_time_count(evs in events()) {
        let mut c = ClockEstimate::default();
        // Our clock: a second between events, from 1 s.
        let mut asked: Vec<i64> = Vec::new();
        let mut answered: Vec<i64> = Vec::new();
        for (i, e) in evs.iter().enumerate() {
            let now = 1_000_000_000 * (i as i64 + 1);
            match *e {
                Event::Ask => {
                    c.asking(now);
                    asked.push(now);
                }
                Event::Answer { echo, ts1, tc1, rtt } => {
                    let ts1 = echo.and_then(|k| asked.get(k).copied()).unwrap_or(ts1);
                    let at = ts1.saturating_add(rtt);
                    let before = c.samples;
                    let taken = c.on_answer(tc1, ts1, at);
                    // Ours: among the last four asked, not answered before.
                    let outstanding = asked.iter().rev().take(4).any(|&a| a == ts1)
                        && !answered.contains(&ts1);
                    if outstanding {
                        answered.push(ts1);
                    }
                    let trusted = tc1 > 0 && (0..=MAX_RTT_NS).contains(&rtt);
                    prop_assert_eq!(taken, outstanding && trusted, "{:?}", e);
                    prop_assert_eq!(c.samples, before + u64::from(taken));
                    if taken {
                        prop_assert_eq!(c.rtt_ns, Some(rtt));
                    }
                    prop_assert!(c.offset_ns.is_none_or(f64::is_finite));
                }
            }
        }
    }
}
