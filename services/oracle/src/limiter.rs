//! The client-side limits in front of every oracle backend: at most
//! `concurrency` queries in flight and at most `requests_per_minute`
//! started in any 60 s window. The scripted teacher goes through them too,
//! so a scripted run can take a real oracle's pace (a person's 10 labels a
//! minute) and show what that costs in wall time.

use std::collections::VecDeque;
use std::sync::Mutex;
use std::time::{Duration, Instant};
use tokio::sync::{Semaphore, SemaphorePermit};

const MINUTE: Duration = Duration::from_secs(60);

/// The start times of the requests of the last minute, and the arithmetic
/// of when the next may start: a sliding window, exact for any burst.
#[derive(Debug)]
pub struct Window {
    per_minute: usize,
    started: VecDeque<Instant>,
}

impl Window {
    /// `per_minute` = 0: no limit.
    pub fn new(per_minute: u32) -> Self {
        Window { per_minute: per_minute as usize, started: VecDeque::new() }
    }

    /// Takes a slot at `now` if one is free (`Ok`), else says how long
    /// until the oldest start of the window leaves it (`Err`).
    pub fn try_start(&mut self, now: Instant) -> Result<(), Duration> {
        if self.per_minute == 0 {
            return Ok(());
        }
        while self.started.front().is_some_and(|&t| now.saturating_duration_since(t) >= MINUTE) {
            self.started.pop_front();
        }
        if self.started.len() < self.per_minute {
            self.started.push_back(now);
            return Ok(());
        }
        let oldest = *self.started.front().expect("the window is full");
        Err(MINUTE - now.saturating_duration_since(oldest))
    }
}

/// Both limits, shared by every query of the gateway.
pub struct Limiter {
    window: Mutex<Window>,
    slots: Semaphore,
}

/// A query's place under the limits: holds its concurrency slot until
/// dropped, and says how long it waited for it.
pub struct Admitted<'a> {
    _slot: SemaphorePermit<'a>,
    pub waited: Duration,
}

impl Limiter {
    /// `concurrency` is at least 1; `requests_per_minute` = 0: no limit.
    pub fn new(requests_per_minute: u32, concurrency: usize) -> Self {
        Limiter { window: Mutex::new(Window::new(requests_per_minute)), slots: Semaphore::new(concurrency.max(1)) }
    }

    /// Waits for a concurrency slot, then for a slot in the minute's window.
    pub async fn admit(&self) -> Admitted<'_> {
        let t0 = Instant::now();
        let slot = self.slots.acquire().await.expect("the semaphore is never closed");
        loop {
            let wait = self.window.lock().unwrap_or_else(std::sync::PoisonError::into_inner).try_start(Instant::now());
            match wait {
                Ok(()) => return Admitted { _slot: slot, waited: t0.elapsed() },
                Err(d) => tokio::time::sleep(d).await,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_burst_of_ten_times_the_limit_never_starts_more_than_the_limit_in_any_minute() {
        let mut w = Window::new(10);
        let t0 = Instant::now();
        let mut starts = Vec::new();
        // 100 requests arrive at once; each retries when told to.
        let mut now = t0;
        while starts.len() < 100 {
            match w.try_start(now) {
                Ok(()) => starts.push(now),
                Err(d) => now += d,
            }
        }
        for (i, &s) in starts.iter().enumerate() {
            let in_minute = starts[i..].iter().take_while(|&&t| t.duration_since(s) < MINUTE).count();
            assert!(in_minute <= 10, "{in_minute} starts in the minute from start {i}");
        }
        // ... and it goes as fast as the limit allows: 10 a minute.
        assert_eq!(starts[99].duration_since(t0), MINUTE * 9);
    }

    #[test]
    fn the_wait_is_until_the_oldest_start_leaves_the_window() {
        let mut w = Window::new(2);
        let t0 = Instant::now();
        assert_eq!(w.try_start(t0), Ok(()));
        assert_eq!(w.try_start(t0 + Duration::from_secs(20)), Ok(()));
        assert_eq!(w.try_start(t0 + Duration::from_secs(30)), Err(Duration::from_secs(30)));
        assert_eq!(w.try_start(t0 + MINUTE), Ok(()), "the first left");
        assert_eq!(w.try_start(t0 + MINUTE), Err(Duration::from_secs(20)));
        assert_eq!(Window::new(0).try_start(t0), Ok(()), "0: no limit");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn no_more_queries_are_in_flight_than_the_concurrency_allows() {
        let limiter = std::sync::Arc::new(Limiter::new(0, 3));
        let (now, most) = (std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0)), std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0)));
        let tasks: Vec<_> = (0..12)
            .map(|_| {
                let (l, now, most) = (limiter.clone(), now.clone(), most.clone());
                tokio::spawn(async move {
                    let _a = l.admit().await;
                    let n = now.fetch_add(1, std::sync::atomic::Ordering::SeqCst) + 1;
                    most.fetch_max(n, std::sync::atomic::Ordering::SeqCst);
                    tokio::time::sleep(Duration::from_millis(20)).await;
                    now.fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
                })
            })
            .collect();
        for t in tasks {
            t.await.unwrap();
        }
        assert_eq!(most.load(std::sync::atomic::Ordering::SeqCst), 3);
    }
}
