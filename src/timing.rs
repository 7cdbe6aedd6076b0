//! Recent-sample statistics for the daemon's own timing (tick jitter, mocap → setpoint
//! latency), published in `/metrics` as quantiles. A fixed ring of the last samples: recording
//! never allocates after start-up.

/// Puts the calling thread under `SCHED_FIFO` at `priority` (1–99): it then runs whenever it is
/// ready, ahead of every normal thread of the machine (the kernel's real-time throttling still
/// keeps 5 % of each second for them). Threads it starts inherit it (the step's helpers, see
/// `step_threads`; the runtime's blocking threads, which resolve a host name). The OS's refusal
/// (no `CAP_SYS_NICE`, and a `RLIMIT_RTPRIO` below `priority`) as its text.
pub fn set_realtime(priority: u8) -> Result<(), String> {
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    let policy = libc::SCHED_FIFO;
    // SAFETY: on Linux, pid 0 is the calling thread; `param` is a valid `sched_param` that the
    // call only reads.
    match unsafe { libc::sched_setscheduler(0, policy, &param) } {
        0 => Ok(()),
        _ => Err(std::io::Error::last_os_error().to_string()),
    }
}

/// Puts the calling thread under `SCHED_BATCH` (no privilege needed), and with it every thread
/// it starts: the scheduler then never lets it preempt a running thread when it wakes, so a
/// helper's bursts wait for the control loop's step to end rather than interrupt it. Its share
/// of the CPU is unchanged. The OS's refusal as its text.
pub fn set_batch() -> Result<(), String> {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: as in `set_realtime`: pid 0 is the calling thread, `param` is only read.
    match unsafe { libc::sched_setscheduler(0, libc::SCHED_BATCH, &param) } {
        0 => Ok(()),
        _ => Err(std::io::Error::last_os_error().to_string()),
    }
}

/// CPU time the calling thread has run (`CLOCK_THREAD_CPUTIME_ID`), s: a step's own work,
/// without the time the thread waited while preempted; `None` if the clock cannot be read.
pub fn thread_cpu_s() -> Option<f64> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec for the call's duration; clock_gettime only
    // writes it and reports failure in its return value.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    (rc == 0).then_some(ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9)
}

/// The last `capacity` samples (seconds) and the totals since start. Recorded by the loop
/// thread, summarised by `/metrics`: priority-inheriting ([`crate::sync`]).
pub struct Samples {
    inner: crate::sync::PiMutex<Ring>,
}

struct Ring {
    buf: Vec<f64>,
    next: usize,
    count: u64,
    max: f64,
}

/// A summary of the recent samples.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Summary {
    /// Samples recorded since start.
    pub count: u64,
    pub p50: f64,
    pub p99: f64,
    /// The largest in the recent window.
    pub max: f64,
    /// The largest since start.
    pub max_ever: f64,
}

impl Samples {
    pub fn new(capacity: usize) -> Samples {
        Samples {
            inner: crate::sync::PiMutex::new(Ring {
                buf: Vec::with_capacity(capacity.max(1)),
                next: 0,
                count: 0,
                max: 0.0,
            }),
        }
    }

    pub fn record(&self, x: f64) {
        if !x.is_finite() {
            return;
        }
        if let Some(mut r) = self.inner.lock() {
            let cap = r.buf.capacity();
            if r.buf.len() < cap {
                r.buf.push(x);
            } else {
                let i = r.next;
                r.buf[i] = x;
            }
            r.next = if r.next + 1 >= cap { 0 } else { r.next + 1 };
            r.count += 1;
            r.max = r.max.max(x);
        }
    }

    /// Quantiles over the recent window (sorts a copy: for `/metrics`, not the hot path).
    pub fn summary(&self) -> Summary {
        let Some(r) = self.inner.lock() else {
            return Summary::default();
        };
        let mut v = r.buf.clone();
        let (count, max_ever) = (r.count, r.max);
        drop(r);
        if v.is_empty() {
            return Summary {
                count,
                max_ever,
                ..Summary::default()
            };
        }
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        Summary {
            count,
            p50: q(0.5),
            p99: q(0.99),
            max: q(1.0),
            max_ever,
        }
    }
}

impl Default for Samples {
    fn default() -> Self {
        Samples::new(2000)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_thread_clock_counts_work_not_sleep() {
        let t0 = thread_cpu_s().expect("the thread's CPU clock");
        std::thread::sleep(std::time::Duration::from_millis(30));
        let slept = thread_cpu_s().expect("the thread's CPU clock") - t0;
        let start = std::time::Instant::now();
        let mut x = 0u64;
        while start.elapsed() < std::time::Duration::from_millis(30) {
            x = std::hint::black_box(x.wrapping_add(1));
        }
        let worked = thread_cpu_s().expect("the thread's CPU clock") - t0 - slept;
        assert!(slept < 0.01, "a 30 ms sleep ran {slept} s");
        assert!(worked > 0.001, "30 ms of work ran {worked} s");
    }

    #[test]
    fn quantiles_over_the_recent_window() {
        let s = Samples::new(100);
        assert_eq!(s.summary().count, 0);
        for i in 0..1000 {
            s.record(f64::from(i % 100));
        }
        s.record(f64::NAN);
        let m = s.summary();
        assert_eq!(m.count, 1000);
        assert_eq!((m.p50, m.max), (50.0, 99.0));
        assert_eq!(m.p99, 98.0);
        // A spike leaves the window but not the all-time maximum.
        s.record(1e6);
        for _ in 0..100 {
            s.record(1.0);
        }
        let m = s.summary();
        assert_eq!((m.max, m.max_ever), (1.0, 1e6));
    }
}
