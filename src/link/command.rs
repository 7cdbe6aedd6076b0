//! The MAVLink command protocol (COMMAND_LONG → COMMAND_ACK) as a **pure** state machine: the
//! session task feeds it time and ACKs and sends what it returns. Resend with an incremented
//! `confirmation` when no ACK arrives within `retry_s`; MAV_RESULT_IN_PROGRESS means the vehicle
//! is working on it (keep waiting, up to `in_progress_s`, without resending); after
//! `max_attempts` sends without an answer the command has timed out.

use super::codec::CommandOutcome;
use mavlink::dialects::common::{MavCmd, MavResult};

/// Timing of the command protocol.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CommandTiming {
    pub retry_s: f64,
    pub max_attempts: u8,
    pub in_progress_s: f64,
}

impl Default for CommandTiming {
    fn default() -> Self {
        CommandTiming {
            retry_s: 0.5,
            // 5 s: at 30 % loss each way an attempt and its ACK both arrive with p = 0.49, so
            // four attempts all fail 7 % of the time (a take-off's arm, parameter write and
            // take-off: one in five), ten 0.1 %.
            max_attempts: 10,
            in_progress_s: 30.0,
        }
    }
}

/// One command in flight.
#[derive(Clone, Debug, PartialEq)]
pub struct Pending {
    pub cmd: MavCmd,
    pub params: [f32; 7],
    /// Sends so far (the next send's `confirmation` is `attempts`).
    pub attempts: u8,
    last_sent_s: f64,
    in_progress_since: Option<f64>,
}

/// What to do next for a pending command.
#[derive(Clone, Debug, PartialEq)]
pub enum Step {
    /// Nothing yet.
    Wait,
    /// (Re)send with this `confirmation`.
    Send { confirmation: u8 },
    /// Finished with this outcome.
    Done(CommandOutcome),
}

impl Pending {
    /// A new command; the caller sends it with confirmation 0 right away.
    pub fn new(cmd: MavCmd, params: [f32; 7], now_s: f64) -> Pending {
        Pending {
            cmd,
            params,
            attempts: 1,
            last_sent_s: now_s,
            in_progress_since: None,
        }
    }

    /// Called on every tick.
    pub fn poll(&mut self, t: &CommandTiming, now_s: f64) -> Step {
        if let Some(since) = self.in_progress_since {
            if now_s - since >= t.in_progress_s {
                return Step::Done(CommandOutcome::TimedOut {
                    attempts: self.attempts,
                });
            }
            return Step::Wait;
        }
        if now_s - self.last_sent_s < t.retry_s {
            return Step::Wait;
        }
        if self.attempts >= t.max_attempts {
            return Step::Done(CommandOutcome::TimedOut {
                attempts: self.attempts,
            });
        }
        let confirmation = self.attempts;
        self.attempts += 1;
        self.last_sent_s = now_s;
        Step::Send { confirmation }
    }

    /// A COMMAND_ACK for this command arrived. `reason` is the vehicle's latest STATUSTEXT.
    pub fn on_ack(&mut self, result: MavResult, reason: Option<String>, now_s: f64) -> Step {
        match result {
            MavResult::MAV_RESULT_IN_PROGRESS => {
                self.in_progress_since.get_or_insert(now_s);
                Step::Wait
            }
            MavResult::MAV_RESULT_ACCEPTED => Step::Done(CommandOutcome::Accepted),
            other => Step::Done(CommandOutcome::from_result(other, reason)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retries_with_incremented_confirmation_then_times_out() {
        let t = CommandTiming {
            max_attempts: 4,
            ..CommandTiming::default()
        };
        let mut p = Pending::new(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0; 7], 0.0);
        assert_eq!(p.poll(&t, 0.2), Step::Wait);
        assert_eq!(p.poll(&t, 0.5), Step::Send { confirmation: 1 });
        assert_eq!(p.poll(&t, 1.0), Step::Send { confirmation: 2 });
        assert_eq!(p.poll(&t, 1.5), Step::Send { confirmation: 3 });
        assert_eq!(
            p.poll(&t, 2.0),
            Step::Done(CommandOutcome::TimedOut { attempts: 4 })
        );
    }

    #[test]
    fn in_progress_waits_without_resending_and_acks_finish() {
        let t = CommandTiming::default();
        let mut p = Pending::new(MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0; 7], 0.0);
        assert_eq!(
            p.on_ack(MavResult::MAV_RESULT_IN_PROGRESS, None, 0.1),
            Step::Wait
        );
        assert_eq!(p.poll(&t, 5.0), Step::Wait, "no resend while in progress");
        assert_eq!(
            p.on_ack(MavResult::MAV_RESULT_ACCEPTED, None, 6.0),
            Step::Done(CommandOutcome::Accepted)
        );
        let mut q = Pending::new(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0; 7], 0.0);
        assert_eq!(
            q.on_ack(
                MavResult::MAV_RESULT_DENIED,
                Some("Arming denied: no position".into()),
                0.1
            ),
            Step::Done(CommandOutcome::Denied {
                code: "MAV_RESULT_DENIED".into(),
                reason: Some("Arming denied: no position".into())
            })
        );
        let mut r = Pending::new(MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0; 7], 0.0);
        r.on_ack(MavResult::MAV_RESULT_IN_PROGRESS, None, 0.0);
        assert_eq!(
            r.poll(&t, 30.0),
            Step::Done(CommandOutcome::TimedOut { attempts: 1 })
        );
    }
}
