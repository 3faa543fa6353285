//! A person as the oracle (`oracle.backend = "human"`): the gateway serves
//! a small labelling page ([`web`]) where the pairs it was asked about wait
//! on a desk ([`desk`]) as two short looping clips side by side; the answer
//! a person gives goes back as the query's outcome once its undo window has
//! passed. The page needs the token printed at start (or set in
//! `ROVED_HUMAN_TOKEN`); without it every request gets 403.

pub mod desk;
pub mod web;

use desk::Desk;
use roved_proto::OracleOutcome;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The environment variable a fixed page token may come from.
pub const TOKEN_VAR: &str = "ROVED_HUMAN_TOKEN";

/// The page's token: `ROVED_HUMAN_TOKEN` when set, else 128 random bits.
pub fn token(env: &dyn Fn(&str) -> Option<String>) -> String {
    env(TOKEN_VAR).map(|t| t.trim().to_string()).filter(|t| !t.is_empty()).unwrap_or_else(|| format!("{:032x}", rand::random::<u128>()))
}

/// The desk shared by the gateway's queries and the page.
pub type SharedDesk = Arc<Mutex<Desk>>;

pub fn lock(d: &Mutex<Desk>) -> std::sync::MutexGuard<'_, Desk> {
    d.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

pub struct HumanOracle {
    desk: SharedDesk,
}

impl HumanOracle {
    /// The oracle on `desk`, and the task that hands answers past their
    /// undo window to the queries waiting for them (every 200 ms).
    pub fn new(desk: SharedDesk) -> Self {
        let d = desk.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(200));
            loop {
                tick.tick().await;
                lock(&d).release(Instant::now());
            }
        });
        HumanOracle { desk }
    }

    /// Puts the pair's clips (PNG frames per side) on the desk and waits
    /// for a person's answer.
    pub async fn judge(&self, pair_id: u64, frames: [Vec<Vec<u8>>; 2]) -> OracleOutcome {
        let answer = lock(&self.desk).offer(pair_id, frames);
        answer.await.unwrap_or(OracleOutcome::Unavailable)
    }
}
