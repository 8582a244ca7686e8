//! The interrupt check every long-running entry point takes, and [`Poll`], which lets the
//! inner loops of a kernel (on any thread) consult it cheaply.

use std::sync::atomic::{AtomicBool, Ordering};

/// An interrupt check: `true` means stop (the kernel then returns
/// [`crate::Error::Interrupted`]). Called between chunks of work on the calling thread and,
/// through [`Poll`], every few thousand units of work from inside the parallel loops, so it
/// must be cheap and callable from any thread (the binding's reads two atomic flags).
pub type Interrupt<'a> = &'a (dyn Fn() -> bool + Sync);

/// An interrupt check that never stops.
pub fn never() -> bool {
    false
}

/// Units of work (pair terms, candidate distances) between two calls of the check from one
/// task: ~1e5 terms take well under a millisecond, and a call costs a few nanoseconds.
pub(crate) const POLL_WORK: usize = 1 << 16;

/// The interrupt as the inner loops of one kernel call consult it: each task counts its own
/// work (a plain counter it owns, no shared write) and calls the check once every
/// [`POLL_WORK`] units; a stop seen by one task is latched for all of them.
pub(crate) struct Poll<'a> {
    interrupt: Interrupt<'a>,
    stopped: AtomicBool,
}

impl<'a> Poll<'a> {
    pub(crate) fn new(interrupt: Interrupt<'a>) -> Poll<'a> {
        Poll {
            interrupt,
            stopped: AtomicBool::new(false),
        }
    }

    /// Adds `work` units to the task's counter `ticks`; when it reaches [`POLL_WORK`], calls
    /// the check. True once any task has seen a stop: the caller then abandons its work (its
    /// partial results are discarded, see [`Poll::stopped`]).
    #[inline(always)]
    pub(crate) fn tick(&self, ticks: &mut usize, work: usize) -> bool {
        *ticks += work;
        if *ticks < POLL_WORK {
            return false;
        }
        *ticks = 0;
        self.check()
    }

    /// Calls the check now; true once any task has seen a stop.
    #[inline]
    pub(crate) fn check(&self) -> bool {
        if self.stopped.load(Ordering::Relaxed) {
            return true;
        }
        if (self.interrupt)() {
            self.stopped.store(true, Ordering::Relaxed);
            return true;
        }
        false
    }

    /// Whether a stop was seen (by [`Poll::tick`] or [`Poll::check`]): the results of the
    /// parallel section that polled are incomplete and must not be used.
    #[inline]
    pub(crate) fn stopped(&self) -> bool {
        self.stopped.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicUsize;

    #[test]
    fn polls_every_poll_work_units_and_latches() {
        let calls = AtomicUsize::new(0);
        let stop_after = 3;
        let check = || calls.fetch_add(1, Ordering::Relaxed) + 1 >= stop_after;
        let poll = Poll::new(&check);
        let mut ticks = 0;
        let mut seen = 0;
        for _ in 0..(POLL_WORK * 10) / 1000 {
            if poll.tick(&mut ticks, 1000) {
                seen += 1;
            }
        }
        // The check ran until it said stop, then the latch answered for it.
        assert_eq!(calls.load(Ordering::Relaxed), stop_after);
        assert!(seen > 0 && poll.stopped());
        let quiet = Poll::new(&never);
        let mut t = 0;
        assert!(!(0..1000).any(|_| quiet.tick(&mut t, POLL_WORK)));
        assert!(!quiet.stopped());
    }
}
