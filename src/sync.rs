//! A mutex with **priority inheritance**, for what the control loop shares with normal threads.
//!
//! With `realtime_priority` the loop thread and its step helpers run `SCHED_FIFO`. A normal
//! thread (a link session on the runtime) that holds a lock the loop then needs can be
//! preempted, inside its critical section, by the FIFO helper waking on its core: the loop
//! waits for the helper's whole share of the step (a millisecond with 500 vehicles), the holder
//! not running, the step late — the classic inversion, seen in `perf record -e
//! sched:sched_switch` of the loop thread as waits in `Udp::send_all`'s sequence lock. A
//! `PTHREAD_PRIO_INHERIT` mutex makes the kernel run the holder at the waiter's priority until
//! it unlocks (a PI futex: the lock word holds the owner's thread id, so the kernel knows whom
//! to boost), and the real-time scheduler moves it to the core the waiting loop thread left.
//! Uncontended, it locks and unlocks in user space like any futex mutex.

use std::cell::UnsafeCell;
use std::mem::MaybeUninit;
use std::ops::{Deref, DerefMut};

/// A mutex whose holder inherits the priority of a thread waiting for it (see the module).
/// No poisoning: a panic while it is held unlocks it (the guard's drop), the value as it was.
pub struct PiMutex<T> {
    /// Boxed: a pthread mutex must not move once initialised.
    raw: Box<UnsafeCell<libc::pthread_mutex_t>>,
    value: UnsafeCell<T>,
}

// SAFETY: the value is reached only through a guard, which exists only while the calling
// thread holds the pthread mutex: one thread at a time, as `std::sync::Mutex`.
unsafe impl<T: Send> Send for PiMutex<T> {}
// SAFETY: as above.
unsafe impl<T: Send> Sync for PiMutex<T> {}

impl<T> PiMutex<T> {
    /// A priority-inheriting mutex holding `value`; a plain one if the C library refuses the
    /// protocol (it does not on Linux with glibc or musl).
    pub fn new(value: T) -> PiMutex<T> {
        let raw = Box::new(UnsafeCell::new(
            // SAFETY: all-zero bytes are a valid (default, unlocked) pthread mutex on Linux,
            // `PTHREAD_MUTEX_INITIALIZER`; it is initialised again just below.
            unsafe { MaybeUninit::<libc::pthread_mutex_t>::zeroed().assume_init() },
        ));
        // SAFETY: `attr` is initialised before use and destroyed after; `raw` points to the
        // boxed mutex, not yet shared with anyone.
        unsafe {
            let mut attr = MaybeUninit::<libc::pthread_mutexattr_t>::uninit();
            if libc::pthread_mutexattr_init(attr.as_mut_ptr()) == 0 {
                let pi = libc::pthread_mutexattr_setprotocol(
                    attr.as_mut_ptr(),
                    libc::PTHREAD_PRIO_INHERIT,
                ) == 0;
                if !pi || libc::pthread_mutex_init(raw.get(), attr.as_ptr()) != 0 {
                    libc::pthread_mutex_init(raw.get(), std::ptr::null());
                }
                libc::pthread_mutexattr_destroy(attr.as_mut_ptr());
            }
        }
        PiMutex {
            raw,
            value: UnsafeCell::new(value),
        }
    }

    /// Waits for the lock (boosting its holder, if the caller's priority is higher); `None`
    /// only if the C library reports an error (it does not for this kind of mutex).
    pub fn lock(&self) -> Option<PiGuard<'_, T>> {
        // SAFETY: `raw` is an initialised mutex that lives as long as `self`.
        (unsafe { libc::pthread_mutex_lock(self.raw.get()) } == 0).then_some(PiGuard {
            m: self,
            _owner_thread: std::marker::PhantomData,
        })
    }
}

impl<T> Drop for PiMutex<T> {
    fn drop(&mut self) {
        // SAFETY: `&mut self`: no guard exists, the mutex is unlocked and never used again.
        unsafe {
            libc::pthread_mutex_destroy(self.raw.get());
        }
    }
}

/// The lock held; unlocks when dropped, on the thread that locked it (not `Send`: a PI mutex
/// is unlocked by its owner only).
pub struct PiGuard<'a, T> {
    m: &'a PiMutex<T>,
    _owner_thread: std::marker::PhantomData<*const ()>,
}

impl<T> Deref for PiGuard<'_, T> {
    type Target = T;
    fn deref(&self) -> &T {
        // SAFETY: the guard's thread holds the mutex.
        unsafe { &*self.m.value.get() }
    }
}

impl<T> DerefMut for PiGuard<'_, T> {
    fn deref_mut(&mut self) -> &mut T {
        // SAFETY: the guard's thread holds the mutex, and `&mut self` makes this the only
        // reference through the guard.
        unsafe { &mut *self.m.value.get() }
    }
}

impl<T> Drop for PiGuard<'_, T> {
    fn drop(&mut self) {
        // SAFETY: the guard's thread locked it (a guard is not `Send`: the same thread).
        unsafe {
            libc::pthread_mutex_unlock(self.m.raw.get());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::PiMutex;
    use std::sync::Arc;

    #[test]
    fn it_excludes_and_counts() {
        let m = Arc::new(PiMutex::new(0u64));
        let threads: Vec<_> = (0..4)
            .map(|_| {
                let m = m.clone();
                std::thread::spawn(move || {
                    for _ in 0..10_000 {
                        let mut g = m.lock().expect("lock");
                        // A read and a write apart: lost updates if two threads were inside.
                        let v = *g;
                        std::hint::black_box(&v);
                        *g = v + 1;
                    }
                })
            })
            .collect();
        for t in threads {
            t.join().expect("thread");
        }
        assert_eq!(*m.lock().expect("lock"), 40_000);
    }

    /// The kernel's priority inheritance is in use: a PI futex's lock word holds the owner's
    /// thread id (a plain futex mutex holds 1 or 2), which is how the kernel finds the thread
    /// to boost. glibc's layout: the word is the mutex's first `int`.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    #[test]
    fn the_lock_word_names_its_owner_as_a_pi_futex_does() {
        let m = PiMutex::new(());
        let word = || unsafe { *(m.raw.get() as *const i32) };
        assert_eq!(word(), 0, "unlocked");
        let g = m.lock().expect("lock");
        let tid = unsafe { libc::gettid() };
        assert_eq!(word() & 0x3fff_ffff, tid, "the owner's thread id");
        drop(g);
        assert_eq!(word(), 0, "unlocked again");
        // And a panic while it is held leaves it usable.
        let m = Arc::new(PiMutex::new(5));
        let m2 = m.clone();
        let r = std::thread::spawn(move || {
            let _g = m2.lock().expect("lock");
            panic!("inside the lock");
        })
        .join();
        assert!(r.is_err());
        assert_eq!(*m.lock().expect("lock after a panic"), 5);
    }
}
