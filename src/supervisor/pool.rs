//! Threads that step parts of a large fleet, kept from one step to the next.
//!
//! A step borrows the vehicles and must be over, on every thread, before the next one starts.
//! `std::thread::scope` gives exactly that, but starts and ends its threads every step: a
//! `clone`, a fresh stack that faults its pages in, and its `munmap` at the end with the
//! cross-core TLB flush that goes with it, 100 times a second. These helpers are started once
//! (by the loop thread, so they inherit its scheduling: `realtime_priority`) and sleep on a
//! condition variable between steps; no thread spins waiting for work.

use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};

/// A step's work, run by every thread at once with that thread's own scratch `L`; it returns
/// the vehicle steps it ran.
pub type Work<'a, L> = dyn Fn(&mut L) -> u64 + Sync + 'a;

enum State<L: 'static> {
    Idle,
    Posted(&'static Work<'static, L>),
    Running,
    /// The steps it ran; `None`: the work panicked on this thread.
    Done(Option<u64>),
    Quit,
}

struct Slot<L: 'static> {
    state: Mutex<State<L>>,
    /// The helper waits here for work (or to quit) ...
    wake: Condvar,
    /// ... and the loop thread here for it to finish.
    done: Condvar,
}

impl<L> Slot<L> {
    /// The lock is never held around anything that can panic, so a poisoned one is still sound.
    fn lock(&self) -> MutexGuard<'_, State<L>> {
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

struct Helper<L: 'static> {
    slot: Arc<Slot<L>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// What one [`Pool::run`] did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Ran {
    /// Threads the work ran on, the caller's included.
    pub threads: usize,
    /// Vehicle steps the helpers ran (not the caller).
    pub helper_steps: u64,
    /// Helpers whose work panicked (their vehicles' steps were cut short this step).
    pub panicked: usize,
}

/// Helper threads, started as a step first needs them.
pub struct Pool<L: Default + Send + 'static> {
    helpers: Vec<Helper<L>>,
    /// Helpers that could not be started (logged at the 1st, 2nd, 4th, … time).
    failed_starts: u64,
}

impl<L: Default + Send + 'static> Default for Pool<L> {
    fn default() -> Self {
        Pool {
            helpers: Vec::new(),
            failed_starts: 0,
        }
    }
}

impl<L: Default + Send + 'static> Pool<L> {
    /// Runs `work` on the calling thread (with `mine`) and on `helpers` helper threads at once,
    /// and returns when it has ended on all of them. A helper that cannot be started leaves its
    /// share to the others (the work must claim its parts, not be handed them).
    pub fn run(&mut self, helpers: usize, work: &Work<'_, L>, mine: &mut L) -> Ran {
        self.start(helpers);
        let posted = &self.helpers[..helpers.min(self.helpers.len())];
        // SAFETY: `work` is only borrowed for this call. A helper holds its copy of the
        // reference from `Posted` until just before it reports `Done` (`serve`), the slot's own
        // copy is overwritten when the helper takes it, and `Finish` (below) waits for every
        // posted helper's `Done` before this function returns or unwinds, so no helper can use
        // it after its real lifetime ends. The lifetime is the only thing changed: same type,
        // same layout.
        let work_static: &'static Work<'static, L> =
            unsafe { std::mem::transmute::<&Work<'_, L>, &'static Work<'static, L>>(work) };
        let mut finish = Finish {
            posted,
            ran: Ran::default(),
        };
        for h in posted {
            *h.slot.lock() = State::Posted(work_static);
            h.slot.wake.notify_one();
        }
        work(mine);
        finish.wait();
        finish.ran
    }

    /// Starts helpers until there are `n` (or one will not start).
    fn start(&mut self, n: usize) {
        while self.helpers.len() < n {
            let slot = Arc::new(Slot {
                state: Mutex::new(State::Idle),
                wake: Condvar::new(),
                done: Condvar::new(),
            });
            let runtime = tokio::runtime::Handle::try_current().ok();
            let theirs = slot.clone();
            let started = std::thread::Builder::new()
                .name("fieldpilot-step".into())
                .spawn(move || serve(&theirs, runtime));
            match started {
                Ok(t) => self.helpers.push(Helper {
                    slot,
                    thread: Some(t),
                }),
                Err(e) => {
                    self.failed_starts += 1;
                    if self.failed_starts.is_power_of_two() {
                        tracing::warn!(error = %e, times = self.failed_starts, "a stepping thread did not start: its vehicles step on the others");
                    }
                    return;
                }
            }
        }
    }
}

impl<L: Default + Send + 'static> Drop for Pool<L> {
    fn drop(&mut self) {
        for h in &self.helpers {
            *h.slot.lock() = State::Quit;
            h.slot.wake.notify_one();
        }
        for h in &mut self.helpers {
            if let Some(t) = h.thread.take() {
                let _ = t.join();
            }
        }
    }
}

/// Waits for the posted helpers to finish, also when the caller's own share panics.
struct Finish<'p, L: 'static> {
    posted: &'p [Helper<L>],
    ran: Ran,
}

impl<L> Finish<'_, L> {
    fn wait(&mut self) {
        self.ran.threads = 1;
        for h in std::mem::take(&mut self.posted) {
            let mut s = h.slot.lock();
            loop {
                match std::mem::replace(&mut *s, State::Idle) {
                    State::Done(Some(n)) => {
                        self.ran.threads += 1;
                        self.ran.helper_steps += n;
                        break;
                    }
                    State::Done(None) => {
                        self.ran.panicked += 1;
                        break;
                    }
                    other @ (State::Posted(_) | State::Running) => {
                        *s = other;
                        s = h.slot.done.wait(s).unwrap_or_else(PoisonError::into_inner);
                    }
                    State::Idle | State::Quit => break,
                }
            }
        }
    }
}

impl<L> Drop for Finish<'_, L> {
    fn drop(&mut self) {
        self.wait();
    }
}

/// A helper's life: wait for work, run it with its own scratch, report, until told to quit.
/// Commands a step issues run as tasks of the daemon's runtime, as from the loop thread.
fn serve<L: Default>(slot: &Slot<L>, runtime: Option<tokio::runtime::Handle>) {
    let _runtime = runtime.as_ref().map(tokio::runtime::Handle::enter);
    let mut lane = L::default();
    loop {
        // The work's reference lives in this block only: it is gone before `Done` lets the
        // caller's borrow end.
        let stepped = {
            let work = {
                let mut s = slot.lock();
                loop {
                    match *s {
                        State::Posted(w) => {
                            *s = State::Running;
                            break w;
                        }
                        State::Quit => return,
                        _ => s = slot.wake.wait(s).unwrap_or_else(PoisonError::into_inner),
                    }
                }
            };
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| work(&mut lane))).ok()
        };
        if stepped.is_none() {
            lane = L::default();
        }
        *slot.lock() = State::Done(stepped);
        slot.done.notify_one();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Claims `items` one at a time from `next` and doubles each, on every thread.
    fn doubling<'a>(
        items: &'a [Mutex<u64>],
        next: &'a AtomicUsize,
    ) -> impl Fn(&mut Vec<u64>) -> u64 + Sync + 'a {
        move |seen: &mut Vec<u64>| {
            let mut n = 0;
            while let Some(item) = items.get(next.fetch_add(1, Ordering::Relaxed)) {
                let mut v = item.lock().unwrap();
                *v *= 2;
                seen.push(*v);
                n += 1;
            }
            n
        }
    }

    #[test]
    fn borrowed_work_runs_on_the_helpers_and_is_over_when_run_returns() {
        let mut pool: Pool<Vec<u64>> = Pool::default();
        let items: Vec<Mutex<u64>> = (1..=10_000).map(Mutex::new).collect();
        let mut mine = Vec::new();
        let mut ids = Vec::new();
        for _ in 0..20 {
            let next = AtomicUsize::new(0);
            let ran = pool.run(3, &doubling(&items, &next), &mut mine);
            assert_eq!(ran.threads, 4);
            assert_eq!(ran.panicked, 0);
            assert!(ran.helper_steps <= 10_000);
            // Every item doubled exactly once this round, whoever claimed it.
            for (i, item) in items.iter().enumerate() {
                assert_eq!(*item.lock().unwrap(), 2 * (i as u64 + 1));
            }
            ids.push(
                pool.helpers
                    .iter()
                    .map(|h| h.thread.as_ref().unwrap().thread().id())
                    .collect::<Vec<_>>(),
            );
            for item in &items {
                *item.lock().unwrap() /= 2;
            }
        }
        // The same three threads every time: started once, not per run.
        assert!(ids.windows(2).all(|w| w[0] == w[1]));
        assert_eq!(ids[0].len(), 3);
    }

    #[test]
    fn a_helper_that_panics_is_reported_and_the_pool_goes_on() {
        let mut pool: Pool<Vec<u64>> = Pool::default();
        let loop_thread = std::thread::current().id();
        let work = |_: &mut Vec<u64>| -> u64 {
            if std::thread::current().id() != loop_thread {
                panic!("a helper's step panics (expected by the test)");
            }
            0
        };
        let ran = pool.run(2, &work, &mut Vec::new());
        assert_eq!((ran.threads, ran.panicked), (1, 2));
        let items: Vec<Mutex<u64>> = (1..=100).map(Mutex::new).collect();
        let next = AtomicUsize::new(0);
        let ran = pool.run(2, &doubling(&items, &next), &mut Vec::new());
        assert_eq!((ran.threads, ran.panicked), (3, 0));
        assert!(items
            .iter()
            .enumerate()
            .all(|(i, v)| *v.lock().unwrap() == 2 * (i as u64 + 1)));
    }

    #[test]
    fn no_helpers_runs_on_the_caller_alone() {
        let mut pool: Pool<Vec<u64>> = Pool::default();
        let items: Vec<Mutex<u64>> = (1..=5).map(Mutex::new).collect();
        let next = AtomicUsize::new(0);
        let mut mine = Vec::new();
        let ran = pool.run(0, &doubling(&items, &next), &mut mine);
        assert_eq!(
            ran,
            Ran {
                threads: 1,
                helper_steps: 0,
                panicked: 0
            }
        );
        assert_eq!(mine, vec![2, 4, 6, 8, 10]);
        assert!(pool.helpers.is_empty());
    }
}
