//! Scheduling priority: a service's background work can give way to the
//! work that paces a run.
//!
//! On Linux a niceness belongs to a thread, and a thread starts with its
//! creator's. A labeller replica renders and embeds on one worker thread,
//! and the render context's own threads (Mesa's llvmpipe) and the compute
//! pool are made from it; lowering that thread's priority before it makes
//! them lowers all of the replica's heavy work, and leaves its messaging
//! threads as they were.
//!
//! On a shared machine (the embedded default runs every service on one)
//! the scheduler then serves the learner and the actor first and the
//! replica mostly in the time they leave; the replica's work waits at most
//! until a round needs it, when the learner waits for it and so leaves it
//! the cores.

/// The highest niceness Linux grants (the lowest priority).
pub const MAX_NICE: i32 = 19;

/// Sets the calling thread's niceness to `nice` (0 ..= [`MAX_NICE`]); the
/// threads it starts afterwards inherit it. An unprivileged process may
/// raise its niceness but not lower it.
pub fn set_this_thread_nice(nice: i32) -> std::io::Result<()> {
    if !(0..=MAX_NICE).contains(&nice) {
        return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("niceness {nice}: must be 0 to {MAX_NICE}")));
    }
    imp::set(nice)
}

/// The calling thread's niceness.
pub fn this_thread_nice() -> std::io::Result<i32> {
    imp::get()
}

#[cfg(target_os = "linux")]
mod imp {
    fn tid() -> libc::id_t {
        // SAFETY: gettid has no preconditions and cannot fail.
        unsafe { libc::gettid() as libc::id_t }
    }

    pub fn set(nice: i32) -> std::io::Result<()> {
        // SAFETY: plain system call on this thread's id; no memory is shared.
        if unsafe { libc::setpriority(libc::PRIO_PROCESS, tid(), nice) } == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error())
        }
    }

    pub fn get() -> std::io::Result<i32> {
        // getpriority may return -1 as a value: errno tells it from a failure.
        // SAFETY: errno is this thread's; the call shares no memory.
        unsafe {
            *libc::__errno_location() = 0;
            let p = libc::getpriority(libc::PRIO_PROCESS, tid());
            match std::io::Error::last_os_error() {
                e if p == -1 && e.raw_os_error() != Some(0) => Err(e),
                _ => Ok(p),
            }
        }
    }
}

#[cfg(not(target_os = "linux"))]
mod imp {
    // Elsewhere a niceness is the whole process's: leave it as it is.
    pub fn set(_nice: i32) -> std::io::Result<()> {
        Err(std::io::Error::new(std::io::ErrorKind::Unsupported, "per-thread priority needs Linux"))
    }

    pub fn get() -> std::io::Result<i32> {
        Err(std::io::Error::new(std::io::ErrorKind::Unsupported, "per-thread priority needs Linux"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lowered_thread_passes_its_niceness_to_the_threads_it_starts_and_no_further() {
        let before = this_thread_nice().unwrap();
        let (own, child) = std::thread::spawn(move || {
            set_this_thread_nice(before.max(7)).unwrap();
            let child = std::thread::spawn(|| this_thread_nice().unwrap()).join().unwrap();
            (this_thread_nice().unwrap(), child)
        })
        .join()
        .unwrap();
        assert_eq!((own, child), (before.max(7), before.max(7)));
        assert_eq!(this_thread_nice().unwrap(), before, "the test's own thread kept its priority");
    }

    #[test]
    fn a_niceness_outside_0_to_19_is_refused() {
        for bad in [-1, 20] {
            let e = std::thread::spawn(move || set_this_thread_nice(bad)).join().unwrap().unwrap_err();
            assert_eq!(e.kind(), std::io::ErrorKind::InvalidInput, "{bad}");
        }
    }
}
