//! The client-side limits in front of every oracle backend: at most
//! `concurrency` queries in flight, at most `requests_per_minute` requests
//! started and at most `tokens_per_minute` tokens spent in any 60 s
//! window. The scripted teacher goes through them too (one request a
//! query), so a scripted run can take a real oracle's pace (a person's 10
//! labels a minute) and show what that costs in wall time; Gemini's two
//! requests per comparison, and every retry, each take a request's slot.
//!
//! With a file ([`Limiter::persisted`]), every request started and every
//! token count is also appended to it, and a restarted gateway starts
//! with the last minute's: a crash and restart cannot burst past the
//! limits either.

use std::collections::VecDeque;
use std::io::Write;
use std::path::Path;
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use tokio::sync::{Semaphore, SemaphorePermit};

const MINUTE: Duration = Duration::from_secs(60);

/// Amounts spent in the last minute (one per request, or a reply's
/// tokens) and the arithmetic of when the next may start: a sliding
/// window, exact for any burst.
#[derive(Debug)]
pub struct Window {
    per_minute: u64,
    spent: VecDeque<(Instant, u64)>,
    total: u64,
}

impl Window {
    /// `per_minute` = 0: no limit.
    pub fn new(per_minute: u64) -> Self {
        Window { per_minute, spent: VecDeque::new(), total: 0 }
    }

    fn forget_before(&mut self, now: Instant) {
        while let Some(&(t, n)) = self.spent.front() {
            if now.saturating_duration_since(t) < MINUTE {
                break;
            }
            self.total -= n;
            self.spent.pop_front();
        }
    }

    /// Whether something may start at `now`: `Ok` while the minute's
    /// total is below the limit, else how long until the oldest amount
    /// leaves the window.
    pub fn room(&mut self, now: Instant) -> Result<(), Duration> {
        if self.per_minute == 0 {
            return Ok(());
        }
        self.forget_before(now);
        if self.total < self.per_minute {
            return Ok(());
        }
        let oldest = self.spent.front().map_or(now, |&(t, _)| t);
        Err(MINUTE - now.saturating_duration_since(oldest))
    }

    /// Counts `amount` spent at `now`.
    pub fn spend(&mut self, now: Instant, amount: u64) {
        if self.per_minute > 0 && amount > 0 {
            self.spent.push_back((now, amount));
            self.total += amount;
        }
    }

    /// Takes one unit at `now` if there is room (`Ok`), else says how long
    /// to wait (a request's slot).
    pub fn try_start(&mut self, now: Instant) -> Result<(), Duration> {
        self.room(now)?;
        self.spend(now, 1);
        Ok(())
    }
}

/// The limits, shared by every query of the gateway.
pub struct Limiter {
    requests: Mutex<Window>,
    tokens: Mutex<Window>,
    slots: Semaphore,
    log: Option<Mutex<std::fs::File>>,
}

fn unix_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

/// The `Instant` of a wall-clock time `ms` (Unix milliseconds) in the
/// past, if it was within the last minute.
fn instant_of(ms: u64, now_ms: u64, now: Instant) -> Option<Instant> {
    let age = Duration::from_millis(now_ms.checked_sub(ms)?);
    (age < MINUTE).then(|| now.checked_sub(age)).flatten()
}

/// A query's place under the limits: holds its concurrency slot until
/// dropped, and says how long it waited for it.
pub struct Admitted<'a> {
    _slot: SemaphorePermit<'a>,
    pub waited: Duration,
}

fn locked(w: &Mutex<Window>) -> std::sync::MutexGuard<'_, Window> {
    w.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

impl Limiter {
    /// `concurrency` is at least 1; a per-minute limit of 0: no limit.
    pub fn new(requests_per_minute: u32, tokens_per_minute: u64, concurrency: usize) -> Self {
        Limiter {
            requests: Mutex::new(Window::new(u64::from(requests_per_minute))),
            tokens: Mutex::new(Window::new(tokens_per_minute)),
            slots: Semaphore::new(concurrency.max(1)),
            log: None,
        }
    }

    /// The limits, with the last minute's requests and tokens read from
    /// `path` (lines `r <unix ms>` and `t <unix ms> <tokens>`; others are
    /// skipped) and new ones appended to it.
    pub fn persisted(requests_per_minute: u32, tokens_per_minute: u64, concurrency: usize, path: &Path) -> std::io::Result<Self> {
        let mut l = Limiter::new(requests_per_minute, tokens_per_minute, concurrency);
        let (now_ms, now) = (unix_ms(), Instant::now());
        let text = if path.exists() { std::fs::read_to_string(path)? } else { String::new() };
        for line in text.lines() {
            let w: Vec<&str> = line.split_whitespace().collect();
            let at = |i: usize| w.get(i).and_then(|x| x.parse::<u64>().ok());
            match (w.first().copied(), at(1).and_then(|ms| instant_of(ms, now_ms, now)), at(2)) {
                (Some("r"), Some(t), _) => locked(&l.requests).spend(t, 1),
                (Some("t"), Some(t), Some(n)) => locked(&l.tokens).spend(t, n),
                _ => {}
            }
        }
        // Only the last minute matters: the file starts again from it.
        let mut keep = String::new();
        for (kind, w) in [("r", &l.requests), ("t", &l.tokens)] {
            for &(t, n) in &locked(w).spent {
                let ms = now_ms.saturating_sub(now.saturating_duration_since(t).as_millis() as u64);
                keep.push_str(&if kind == "r" { format!("r {ms}\n") } else { format!("t {ms} {n}\n") });
            }
        }
        std::fs::write(path, keep)?;
        l.log = Some(Mutex::new(std::fs::OpenOptions::new().append(true).open(path)?));
        Ok(l)
    }

    fn record(&self, line: String) {
        if let Some(f) = &self.log {
            let mut f = f.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
            if let Err(e) = f.write_all(line.as_bytes()) {
                tracing::warn!(error = %e, "cannot record a request for the rate limits");
            }
        }
    }

    /// Waits for a concurrency slot (held by a query for all its requests).
    pub async fn slot(&self) -> Admitted<'_> {
        let t0 = Instant::now();
        let slot = self.slots.acquire().await.expect("the semaphore is never closed");
        Admitted { _slot: slot, waited: t0.elapsed() }
    }

    /// Waits until the minute's tokens are below their limit and a
    /// request's slot in the minute is free, and takes it; returns the wait.
    pub async fn request(&self) -> Duration {
        let t0 = Instant::now();
        loop {
            let wait = locked(&self.tokens).room(Instant::now()).and_then(|()| locked(&self.requests).try_start(Instant::now()));
            match wait {
                Ok(()) => {
                    self.record(format!("r {}\n", unix_ms()));
                    return t0.elapsed();
                }
                Err(d) => tokio::time::sleep(d).await,
            }
        }
    }

    /// Counts the tokens a reply says it used.
    pub fn spent_tokens(&self, tokens: u64) {
        if tokens > 0 {
            locked(&self.tokens).spend(Instant::now(), tokens);
            self.record(format!("t {} {tokens}\n", unix_ms()));
        }
    }

    /// A query of one request: its slot, then its request.
    pub async fn admit(&self) -> Admitted<'_> {
        let mut a = self.slot().await;
        a.waited += self.request().await;
        a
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

    #[test]
    fn tokens_hold_back_the_next_request_until_the_minute_spent_is_below_the_limit() {
        let mut w = Window::new(1000);
        let t0 = Instant::now();
        assert_eq!(w.room(t0), Ok(()));
        w.spend(t0, 600);
        assert_eq!(w.room(t0), Ok(()), "600 of 1000");
        w.spend(t0 + Duration::from_secs(10), 600);
        assert_eq!(w.room(t0 + Duration::from_secs(15)), Err(Duration::from_secs(45)), "1200: until the first 600 leave");
        assert_eq!(w.room(t0 + MINUTE), Ok(()), "600 left in the window");
        w.spend(t0 + MINUTE, 500);
        assert_eq!(w.room(t0 + MINUTE), Err(Duration::from_secs(10)));
        let mut none = Window::new(0);
        none.spend(t0, 1 << 40);
        assert_eq!(none.room(t0), Ok(()), "0: no limit, nothing kept");
        assert!(none.spent.is_empty());
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_restarted_limiter_starts_with_the_last_minutes_requests_and_tokens() {
        let dir = std::env::temp_dir().join(format!("roved-limiter-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("rate.log");
        let old = unix_ms() - 120_000;
        std::fs::write(&path, format!("r {old}\nt {old} 999999\ngarbage\n")).unwrap();
        {
            let l = Limiter::persisted(2, 1000, 4, &path).unwrap();
            assert!(locked(&l.requests).spent.is_empty() && locked(&l.tokens).spent.is_empty(), "older than a minute: forgotten");
            l.request().await;
            l.request().await;
            l.spent_tokens(1500);
        }
        let l = Limiter::persisted(2, 1000, 4, &path).unwrap();
        let now = Instant::now();
        assert!(locked(&l.requests).try_start(now).is_err(), "the two requests of the last run still count");
        assert!(locked(&l.tokens).room(now).is_err(), "so do its tokens");
        assert_eq!(std::fs::read_to_string(&path).unwrap().lines().count(), 3, "the file holds the last minute only");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn no_more_queries_are_in_flight_than_the_concurrency_allows() {
        let limiter = std::sync::Arc::new(Limiter::new(0, 0, 3));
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
