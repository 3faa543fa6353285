//! The learner's thread: feeds [`Learner`] what arrives, does the work its
//! schedule asks for, and keeps its other duties going whatever the
//! feedback rounds do. Messaging-free: the wiring hands it an [`Inbox`] of
//! channels and an [`Outbox`], so tests drive it without Zenoh.
//!
//! A label round never stalls the loop. The request goes out through
//! [`Outbox::ask_labels`] and the loop goes on: run control and heartbeat
//! figures every 100 ms, weights on their cadence (and again every few
//! seconds if unchanged), a checkpoint on shutdown. A failed or lost
//! answer is asked again, up to `feedback.label_attempts` times, then the
//! round is given up. Whether SAC updates meanwhile is
//! `feedback.train_while_waiting` (B-Pref waits).

use crate::cadence::Cadence;
use crate::journal::Journal;
use crate::learner::{Learner, Work};
use crate::stats::{parts_line, parts_since};
use crate::LearnerError;
use roved_proto::{FrameEmbeddings, LabelBatch, LabelRequest, RunControl, TransitionBatch, WeightSnapshot};
use std::path::{Path, PathBuf};
use std::sync::mpsc::Receiver;
use std::time::{Duration, Instant};

/// What the learner sends out.
pub trait Outbox {
    fn control(&mut self, control: &RunControl);
    fn weights(&mut self, snapshot: &WeightSnapshot);
    /// Sends a round's label request and returns at once; the answer, or
    /// why none came, arrives on [`Inbox::labels`].
    fn ask_labels(&mut self, request: &LabelRequest);
    /// The heartbeat's figures and whether the run is finished.
    fn figures(&mut self, figures: Vec<(String, f64)>, finished: bool);
    /// A round's labels were trained on, `waited` after the round was
    /// first asked (its attempts included).
    fn round_taken(&mut self, _batch: &LabelBatch, _waited: Duration) {}
}

/// The answer to one label request.
#[derive(Debug, Clone, PartialEq)]
pub enum LabelAnswer {
    Labels(LabelBatch),
    Failed { request_id: u64, error: String },
}

/// What the subscriptions and the label requests hand the learner thread.
pub struct Inbox {
    pub transitions: Receiver<TransitionBatch>,
    pub embeddings: Receiver<FrameEmbeddings>,
    pub labels: Receiver<LabelAnswer>,
}

/// Time of the learner thread outside the algorithm.
#[derive(Debug, Default, Clone, Copy)]
struct Clock {
    /// Waiting for transitions.
    idle: Duration,
    /// Storing what arrived.
    ingest: Duration,
    /// Publishing weights and run control.
    publish: Duration,
    /// Waiting, with nothing else to do, for a round's labels.
    label_wait: Duration,
}

impl Clock {
    /// Each part by the name the heartbeat gives it, in seconds.
    fn parts(&self) -> [(&'static str, f64); 4] {
        [
            ("idle_s", self.idle.as_secs_f64()),
            ("ingest_s", self.ingest.as_secs_f64()),
            ("publish_s", self.publish.as_secs_f64()),
            ("label_wait_s", self.label_wait.as_secs_f64()),
        ]
    }
}

/// The label request in flight and its attempts.
struct Asking {
    request_id: u64,
    attempts: u32,
    /// When to send it again after a failed attempt.
    retry_at: Option<Instant>,
    /// When its first attempt was sent.
    first_asked: Instant,
}

/// How long after a failed attempt a request is sent again.
pub const RETRY_AFTER: Duration = Duration::from_secs(1);
/// Unchanged weights are published again after this long.
pub const RESEND_WEIGHTS_AFTER: Duration = Duration::from_secs(5);

pub struct Driver<'a> {
    learner: &'a mut Learner,
    checkpoints: PathBuf,
    cadence: Cadence,
    clock: Clock,
    asking: Option<Asking>,
    retry_after: Duration,
    stale_answers: u64,
    started: Instant,
    last_control: Option<Instant>,
    finished: bool,
    journal: Option<Journal>,
    /// The thread's clocks (`round_parts`) as they read at the end of the
    /// last feedback round, or at the start.
    round_mark: Vec<(&'static str, f64)>,
}

impl<'a> Driver<'a> {
    /// A driver writing checkpoints to `checkpoints/latest` and the final
    /// weights to `checkpoints/final`.
    pub fn new(learner: &'a mut Learner, checkpoints: &Path) -> Self {
        let c = learner.config();
        let cadence = Cadence::new(c.sac.publish_every, RESEND_WEIGHTS_AFTER, c.run.checkpoint_every, learner.processed());
        let mut driver = Driver {
            learner,
            checkpoints: checkpoints.to_path_buf(),
            cadence,
            clock: Clock::default(),
            asking: None,
            retry_after: RETRY_AFTER,
            stale_answers: 0,
            started: Instant::now(),
            last_control: None,
            finished: false,
            journal: None,
            round_mark: Vec::new(),
        };
        driver.round_mark = driver.round_parts();
        driver
    }

    /// Journals every answered round in `journal` before it is trained on,
    /// and empties it after each checkpoint.
    pub fn with_journal(mut self, journal: Journal) -> Self {
        self.journal = Some(journal);
        self
    }

    /// Writes `checkpoints/latest`, then empties the journal it now holds.
    fn checkpoint(&mut self) -> Result<(), LearnerError> {
        self.learner.save_checkpoint(&self.latest())?;
        if let Some(j) = &mut self.journal {
            j.clear().map_err(|e| LearnerError::io(j.path(), e))?;
        }
        Ok(())
    }

    /// Waits `d` (instead of [`RETRY_AFTER`]) before asking again.
    pub fn retry_after(mut self, d: Duration) -> Self {
        self.retry_after = d;
        self
    }

    fn latest(&self) -> PathBuf {
        self.checkpoints.join("latest")
    }

    /// Runs until the run is over and `stop` returns true, or until `stop`
    /// returns true earlier; on an early stop it writes a checkpoint (the
    /// outstanding round included) for `--resume`.
    pub fn run(mut self, inbox: &Inbox, out: &mut dyn Outbox, stop: &dyn Fn() -> bool) -> Result<(), LearnerError> {
        if let Some(req) = self.learner.pending_request().cloned() {
            tracing::info!(request = req.request_id, pairs = req.pairs.len(), "asking again for the round outstanding at the checkpoint or cut off by a crash");
            self.ask(&req, out);
        }
        while !stop() {
            let t = Instant::now();
            self.drain(inbox)?;
            self.clock.ingest += t.elapsed();
            self.handle_labels(inbox, out)?;
            self.housekeeping(out)?;
            if self.finished {
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
            let before = self.learner.sac().updates();
            let work = self.learner.poll()?;
            if self.cadence.publish_due(before, self.learner.sac().updates()) {
                self.publish_weights(out)?;
            }
            match work {
                Work::Idle => {
                    let t = Instant::now();
                    let got = inbox.transitions.recv_timeout(Duration::from_millis(20));
                    if self.learner.awaiting_labels() {
                        self.clock.label_wait += t.elapsed();
                    } else {
                        self.clock.idle += t.elapsed();
                    }
                    if let Ok(b) = got {
                        let t = Instant::now();
                        self.learner.add_transitions(&b)?;
                        self.clock.ingest += t.elapsed();
                    }
                }
                Work::Query(req) => {
                    self.journal_asked()?;
                    self.ask(&req, out)
                }
                Work::Stepped { .. } => {
                    if self.cadence.checkpoint_due(self.learner.processed()) {
                        self.checkpoint()?;
                        tracing::info!(steps = self.learner.processed(), "checkpoint");
                    }
                }
                Work::Finished => self.finish(inbox, out)?,
            }
        }
        if !self.finished {
            self.checkpoint()?;
            tracing::info!(
                steps = self.learner.processed(),
                labels_outstanding = self.learner.awaiting_labels(),
                "checkpoint on shutdown; continue with `roved train --resume`"
            );
        }
        out.figures(self.figures(), self.finished);
        Ok(())
    }

    /// Stores everything that has arrived.
    fn drain(&mut self, inbox: &Inbox) -> Result<(), LearnerError> {
        while let Ok(b) = inbox.transitions.try_recv() {
            self.learner.add_transitions(&b)?;
        }
        while let Ok(e) = inbox.embeddings.try_recv() {
            self.learner.add_embeddings(&e);
        }
        Ok(())
    }

    fn ask(&mut self, req: &LabelRequest, out: &mut dyn Outbox) {
        let (attempts, first_asked) = match &self.asking {
            Some(a) if a.request_id == req.request_id => (a.attempts + 1, a.first_asked),
            _ => (1, Instant::now()),
        };
        out.ask_labels(req);
        self.asking = Some(Asking { request_id: req.request_id, attempts, retry_at: None, first_asked });
    }

    /// Applies arrived answers; schedules or sends a repeat after a failure.
    fn handle_labels(&mut self, inbox: &Inbox, out: &mut dyn Outbox) -> Result<(), LearnerError> {
        while let Ok(answer) = inbox.labels.try_recv() {
            match answer {
                LabelAnswer::Labels(batch) => match self.journal_then_apply(&batch)? {
                    Some(stats) => {
                        if let Some(a) = self.asking.take() {
                            out.round_taken(&batch, a.first_asked.elapsed());
                        }
                        tracing::info!(
                            labelled = batch.labels.iter().filter(|l| l.preference.is_some()).count(),
                            oracle_used = batch.oracle_used,
                            budget = batch.oracle_budget,
                            prefs = self.learner.prefs().len(),
                            ?stats,
                            alpha = self.learner.stats().last_update.alpha,
                            sac_batch_reward = self.learner.stats().last_batch_reward,
                            "feedback round"
                        );
                        let times = self.round_times();
                        tracing::info!(round = self.learner.feedback().rounds(), "time since the last round: {times}");
                    }
                    None => self.stale_answers += 1,
                },
                LabelAnswer::Failed { request_id, error } => {
                    let max = self.learner.config().feedback.label_attempts;
                    match &mut self.asking {
                        Some(a) if a.request_id == request_id && a.retry_at.is_none() => {
                            if a.attempts < max {
                                tracing::warn!(request = request_id, attempt = a.attempts, %error, "no labels; asking again");
                                a.retry_at = Some(Instant::now() + self.retry_after);
                            } else {
                                tracing::error!(request = request_id, attempts = a.attempts, %error, "no labels; the round is given up and training goes on");
                                self.asking = None;
                                self.learner.abandon_labels();
                            }
                        }
                        _ => self.stale_answers += 1,
                    }
                }
            }
        }
        let due = self.asking.as_ref().and_then(|a| a.retry_at).is_some_and(|t| Instant::now() >= t);
        if due {
            if let Some(req) = self.learner.pending_request().cloned() {
                self.ask(&req, out);
            } else {
                self.asking = None;
            }
        }
        Ok(())
    }

    /// Run control and figures every 100 ms; unchanged weights again now
    /// and then. The control's start is the next step the learner expects,
    /// so an actor started anew (after a crash, or a resume) goes on there.
    fn housekeeping(&mut self, out: &mut dyn Outbox) -> Result<(), LearnerError> {
        let now = Instant::now();
        if self.last_control.is_none_or(|t| now.duration_since(t) > Duration::from_millis(100)) {
            let (start_seq, start_episode) = (self.learner.received(), self.learner.next_episode());
            let control = RunControl {
                allowed_env_steps: self.learner.allowed_env_steps(),
                start_seq,
                start_episode,
                stop: self.finished,
                learner_epoch: self.learner.epoch(),
            };
            out.control(&control);
            self.clock.publish += now.elapsed();
            self.last_control = Some(now);
            out.figures(self.figures(), self.finished);
        }
        if self.cadence.resend_due(now) {
            self.publish_weights(out)?;
        }
        Ok(())
    }

    fn publish_weights(&mut self, out: &mut dyn Outbox) -> Result<(), LearnerError> {
        let t = Instant::now();
        out.weights(&self.learner.policy_snapshot()?);
        self.cadence.published(Instant::now());
        self.clock.publish += t.elapsed();
        Ok(())
    }

    /// Journals the round `batch` answers (synced), then trains on it.
    fn journal_then_apply(&mut self, batch: &LabelBatch) -> Result<Option<crate::reward_model::RewardTrainStats>, LearnerError> {
        if let (Some(j), Some(round)) = (&mut self.journal, self.learner.journal_round(batch)) {
            j.append(&round).map_err(|e| LearnerError::io(j.path(), e))?;
        }
        self.learner.apply_labels(batch)
    }

    /// Journals the round about to be asked (synced): a crash before its
    /// answer arrives leaves the resumed learner the same pairs to ask
    /// again, which the oracle answers from its ledger, unpaid.
    fn journal_asked(&mut self) -> Result<(), LearnerError> {
        if let (Some(j), Some(round)) = (&mut self.journal, self.learner.journal_asked()) {
            j.append(&round).map_err(|e| LearnerError::io(j.path(), e))?;
        }
        Ok(())
    }

    /// The end of the run: the last embeddings, weights, checkpoint.
    fn finish(&mut self, inbox: &Inbox, out: &mut dyn Outbox) -> Result<(), LearnerError> {
        let (renders, drain_s) = (self.learner.config().renders_frames(), self.learner.config().vle.drain_timeout_s);
        if renders {
            self.wait_for_embeddings(inbox, Duration::from_secs_f64(drain_s))?;
        }
        self.publish_weights(out)?;
        self.checkpoint()?;
        self.learner.save_weights(&self.checkpoints.join("final"))?;
        tracing::info!(steps = self.learner.processed(), updates = self.learner.sac().updates(), "run finished");
        self.finished = true;
        out.figures(self.figures(), true);
        Ok(())
    }

    /// Waits (at most `timeout`) for the embeddings still in flight, so that
    /// the final checkpoint has them.
    fn wait_for_embeddings(&mut self, inbox: &Inbox, timeout: Duration) -> Result<(), LearnerError> {
        let end = Instant::now() + timeout;
        loop {
            self.drain(inbox)?;
            let missing = self.learner.missing_embeddings();
            if missing == 0 {
                return Ok(());
            }
            if Instant::now() >= end {
                tracing::warn!(missing, "frames still without embeddings after {timeout:?}; checkpointing without them");
                return Ok(());
            }
            if let Ok(e) = inbox.embeddings.recv_timeout(Duration::from_millis(50)) {
                self.learner.add_embeddings(&e);
            }
        }
    }

    fn figures(&self) -> Vec<(String, f64)> {
        let mut v = self.learner.figures();
        v.extend([("label_answers_stale".to_string(), self.stale_answers as f64), ("wall_s".into(), self.started.elapsed().as_secs_f64())]);
        v.extend(self.clock.parts().iter().map(|(n, s)| (n.to_string(), *s)));
        v
    }

    /// The wall time and each part of the thread's time so far, by the
    /// heartbeat's names.
    fn round_parts(&self) -> Vec<(&'static str, f64)> {
        let mut v = vec![("wall_s", self.started.elapsed().as_secs_f64())];
        v.extend(self.learner.stats().timing().parts());
        v.extend(self.clock.parts());
        v
    }

    /// The wall time and each part's time since the last round's labels
    /// were taken (or since the start), as one log line; marks now as the
    /// next round's start.
    fn round_times(&mut self) -> String {
        let now = self.round_parts();
        let line = parts_line(&parts_since(&now, &self.round_mark));
        self.round_mark = now;
        line
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{steps, tiny_config};
    use roved_proto::{Label, LabelSource, OracleBackend, OracleOutcome, Preference};
    use roved_runtime::config::{Method, RunConfig};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::mpsc::{channel, Sender};
    use std::sync::{Arc, Mutex};

    fn cfg() -> RunConfig {
        let mut c = tiny_config(Method::Pebble);
        c.sac.publish_every = 50;
        c
    }

    /// What the learner sent, as the test sees it.
    #[derive(Default)]
    struct Sent {
        controls: usize,
        weights: usize,
        asks: Vec<LabelRequest>,
        figures: Vec<(String, f64)>,
        finished: bool,
    }

    impl Sent {
        fn figure(&self, name: &str) -> f64 {
            self.figures.iter().find(|(n, _)| n == name).map_or(f64::NAN, |f| f.1)
        }
    }

    /// Records everything; answers label requests with `answer` (none: the
    /// request is lost).
    struct Recorder {
        sent: Arc<Mutex<Sent>>,
        labels: Sender<LabelAnswer>,
        answer: fn(&LabelRequest) -> Option<LabelAnswer>,
    }

    impl Outbox for Recorder {
        fn control(&mut self, _: &RunControl) {
            self.sent.lock().unwrap().controls += 1;
        }
        fn weights(&mut self, _: &WeightSnapshot) {
            self.sent.lock().unwrap().weights += 1;
        }
        fn ask_labels(&mut self, r: &LabelRequest) {
            self.sent.lock().unwrap().asks.push(r.clone());
            if let Some(a) = (self.answer)(r) {
                self.labels.send(a).unwrap();
            }
        }
        fn figures(&mut self, f: Vec<(String, f64)>, finished: bool) {
            let mut s = self.sent.lock().unwrap();
            s.figures = f;
            s.finished = finished;
        }
    }

    fn all_right(r: &LabelRequest) -> LabelBatch {
        let labels = r
            .pairs
            .iter()
            .map(|p| Label {
                pair_id: p.pair_id,
                preference: Some(Preference::Right),
                source: LabelSource::Oracle(OracleBackend::Scripted),
                outcome: OracleOutcome::Answered(Preference::Right),
            })
            .collect();
        LabelBatch { request_id: r.request_id, labels, oracle_used: r.pairs.len() as u64, oracle_budget: 30, oracle_exhausted: false }
    }

    /// A driver on its own thread: the senders of its inbox, what it sent,
    /// its stop flag and its join handle (which returns the learner).
    struct Running {
        transitions: Sender<TransitionBatch>,
        labels: Sender<LabelAnswer>,
        sent: Arc<Mutex<Sent>>,
        stop: Arc<AtomicBool>,
        handle: std::thread::JoinHandle<Learner>,
    }

    fn start(mut learner: Learner, dir: PathBuf, answer: fn(&LabelRequest) -> Option<LabelAnswer>) -> Running {
        let (tx, transitions) = channel();
        let (_etx, embeddings) = channel();
        let (ltx, labels) = channel();
        let sent = Arc::new(Mutex::new(Sent::default()));
        let stop = Arc::new(AtomicBool::new(false));
        let mut out = Recorder { sent: sent.clone(), labels: ltx.clone(), answer };
        let flag = stop.clone();
        let handle = std::thread::spawn(move || {
            let _keep = _etx;
            let inbox = Inbox { transitions, embeddings, labels };
            Driver::new(&mut learner, &dir).retry_after(Duration::from_millis(10)).run(&inbox, &mut out, &|| flag.load(Ordering::Relaxed)).unwrap();
            learner
        });
        Running { transitions: tx, labels: ltx, sent, stop, handle }
    }

    fn wait_until(what: &str, mut cond: impl FnMut() -> bool) {
        let end = Instant::now() + Duration::from_secs(60);
        while !cond() {
            assert!(Instant::now() < end, "timed out waiting until {what}");
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    fn temp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("roved-driver-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn an_unanswered_round_stalls_training_but_not_control_figures_or_the_shutdown_checkpoint() {
        let dir = temp_dir("unanswered");
        let r = start(Learner::new(&cfg(), 3, 2).unwrap(), dir.clone(), |_| None);
        r.transitions.send(steps(0, 1000)).unwrap();
        wait_until("the first round is asked", || !r.sent.lock().unwrap().asks.is_empty());
        let (controls, weights) = {
            let s = r.sent.lock().unwrap();
            (s.controls, s.weights)
        };
        std::thread::sleep(Duration::from_millis(700));
        {
            let s = r.sent.lock().unwrap();
            assert!(s.controls >= controls + 3, "run control goes on: {} then {}", controls, s.controls);
            assert_eq!(s.figure("env_steps"), 200.0, "B-Pref waits for the labels at the round's step");
            assert_eq!(s.figure("labels_pending"), 10.0);
            assert!(s.figure("label_wait_s") > 0.5, "{}", s.figure("label_wait_s"));
            assert!(s.weights >= weights, "weights were published before");
            assert_eq!(s.asks.len(), 1, "a reply still pending is not asked twice");
        }
        r.stop.store(true, Ordering::Relaxed);
        let learner = r.handle.join().unwrap();
        let asked = learner.pending_request().cloned().unwrap();

        // The checkpoint written on shutdown holds the outstanding round;
        // a resumed learner asks for it again, first thing, and goes on.
        let mut back = Learner::new(&cfg(), 3, 2).unwrap();
        back.load_checkpoint(&dir.join("latest")).unwrap();
        assert_eq!(back.pending_request(), Some(&asked));
        assert_eq!(back.processed(), 200);
        let r = start(back, dir.clone(), |req| Some(LabelAnswer::Labels(all_right(req))));
        wait_until("the run finishes", || r.sent.lock().unwrap().finished);
        r.stop.store(true, Ordering::Relaxed);
        let done = r.handle.join().unwrap();
        let s = r.sent.lock().unwrap();
        assert_eq!(s.asks[0], asked, "the same request, so the gateway's ledger answers it free");
        assert_eq!(s.asks.iter().map(|a| a.pairs.len()).collect::<Vec<_>>(), vec![10, 8, 8]);
        assert_eq!(done.processed(), 1000);
        assert_eq!(done.prefs().len(), 26);
        assert!(dir.join("final").join("actor.safetensors").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_failed_round_is_asked_again_then_given_up_and_training_goes_on() {
        let dir = temp_dir("failed");
        let mut c = cfg();
        c.feedback.label_attempts = 2;
        let r =
            start(Learner::new(&c, 3, 2).unwrap(), dir.clone(), |req| Some(LabelAnswer::Failed { request_id: req.request_id, error: "router down".into() }));
        r.transitions.send(steps(0, 1000)).unwrap();
        wait_until("the run finishes", || r.sent.lock().unwrap().finished);
        // A late answer to a given-up round is ignored.
        r.labels.send(LabelAnswer::Labels(all_right(&r.sent.lock().unwrap().asks[0]))).unwrap();
        std::thread::sleep(Duration::from_millis(300));
        r.stop.store(true, Ordering::Relaxed);
        let done = r.handle.join().unwrap();
        let s = r.sent.lock().unwrap();
        let ids: Vec<u64> = s.asks.iter().map(|a| a.request_id).collect();
        assert_eq!(ids, vec![0, 0, 1, 1, 2, 2], "each round asked twice, then given up");
        assert_eq!(s.figure("label_rounds_abandoned"), 3.0);
        assert_eq!(s.figure("label_answers_stale"), 1.0);
        assert_eq!((done.processed(), done.prefs().len()), (1000, 0));
        assert_eq!(done.sac().updates(), 900, "no critic reset: no round completed");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn training_goes_on_while_waiting_when_configured() {
        let dir = temp_dir("train-on");
        let mut c = cfg();
        c.feedback.train_while_waiting = true;
        let r = start(Learner::new(&c, 3, 2).unwrap(), dir.clone(), |_| None);
        r.transitions.send(steps(0, 1000)).unwrap();
        wait_until("every step is processed", || r.sent.lock().unwrap().figure("env_steps") == 1000.0);
        r.stop.store(true, Ordering::Relaxed);
        let done = r.handle.join().unwrap();
        let s = r.sent.lock().unwrap();
        assert_eq!(s.asks.len(), 1, "no new round while one is outstanding");
        assert!(done.awaiting_labels());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
