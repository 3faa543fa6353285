//! The router's second job: every transition's frame rendered and embedded
//! once, by whichever labeller replica is free.
//!
//! Simulator states come in from the actor on their own key; [`jobs_of`]
//! cuts each batch into frame jobs; a [`Pool`] picks a replica per job by
//! outstanding load and takes back the jobs of a replica whose liveliness
//! token goes away; each job's first valid result is published to the
//! learner, once.

use crate::pool::Pool;
use roved_proto::{encode, FrameEmbeddings, FrameJob, Keys, StateBatch};
use roved_runtime::config::VleSection;
use roved_runtime::service::Client;
use roved_runtime::Service;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use zenoh::sample::SampleKind;

/// Frame jobs of at most `per_job` frames of `batch` (one episode, with its
/// scene), ids from `next_id` on.
pub fn jobs_of(batch: &StateBatch, per_job: usize, next_id: &mut u64) -> Vec<FrameJob> {
    batch
        .frames
        .chunks(per_job.max(1))
        .map(|frames| {
            let job_id = *next_id;
            *next_id += 1;
            FrameJob {
                job_id,
                actor: batch.actor,
                episode: batch.episode,
                scene: batch.scene.clone(),
                frames: frames.to_vec(),
                learner_epoch: batch.learner_epoch,
            }
        })
        .collect()
}

/// Whether a replica's answer is the embedding of exactly this job.
pub fn answers(job: &FrameJob, e: &FrameEmbeddings) -> bool {
    e.is_consistent()
        && e.job_id == job.job_id
        && e.actor == job.actor
        && e.learner_epoch == job.learner_epoch
        && e.seqs.len() == job.frames.len()
        && e.seqs.iter().zip(&job.frames).all(|(s, f)| *s == f.seq)
}

/// Counts for the heartbeat.
#[derive(Default)]
pub struct FrameFigures {
    pub frames_published: AtomicU64,
    pub jobs_published: AtomicU64,
    pub jobs_resent: AtomicU64,
    pub stale_results: AtomicU64,
    pub replicas: AtomicU64,
    pub queued: AtomicU64,
    /// Milliseconds from the first job sent to the latest result passed on.
    pub busy_ms: AtomicU64,
}

impl FrameFigures {
    /// The heartbeat's figures.
    pub fn figures(&self) -> Vec<(String, f64)> {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed) as f64;
        vec![
            ("frames_published".to_string(), g(&self.frames_published)),
            ("jobs_published".into(), g(&self.jobs_published)),
            ("jobs_resent".into(), g(&self.jobs_resent)),
            ("stale_results".into(), g(&self.stale_results)),
            ("labeller_replicas".into(), g(&self.replicas)),
            ("jobs_queued".into(), g(&self.queued)),
            ("embedding_busy_s".into(), g(&self.busy_ms) / 1000.0),
        ]
    }
}

enum Event {
    Batch(StateBatch),
    Join(String),
    Leave(String),
    Done { id: u64, replica: String, result: Result<FrameEmbeddings, String> },
    Retry { id: u64, replica: String },
}

/// Runs the frame dispatch until shutdown.
pub async fn run(svc: &Service, figures: Arc<FrameFigures>) -> anyhow::Result<()> {
    let cfg: VleSection = svc.config.vle.clone();
    let keys: Keys = svc.keys.clone();
    let m = &svc.metrics;
    let jobs_total = m.counter_vec("router_frame_jobs_total", "Frame jobs by outcome", &["outcome"]);
    let frames_total = m.counter_vec("router_frames_embedded_total", "Frames embedded and passed to the learner, by replica", &["replica"]);
    let replicas_gauge = m.gauge("router_labeller_replicas", "Live labeller replicas");
    let queued_gauge = m.gauge("router_frame_jobs_queued", "Frame jobs waiting for a replica");
    let in_flight_gauge = m.gauge_vec("router_frame_jobs_in_flight", "Frame jobs sent to a replica and not answered yet, by replica", &["replica"]);

    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Event>();
    let t = tx.clone();
    let _states = svc.subscribe(keys.states(), move |b: StateBatch| drop(t.send(Event::Batch(b)))).await?;
    let (t, k) = (tx.clone(), keys.clone());
    let _alive = svc
        .session
        .liveliness()
        .declare_subscriber(keys.labeller_ready_any())
        .history(true)
        .callback(move |s| {
            if let Some(name) = k.instance_of(s.key_expr().as_str()) {
                let _ = t.send(if s.kind() == SampleKind::Put { Event::Join(name) } else { Event::Leave(name) });
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("follow labeller liveliness: {e}"))?;
    let publisher = svc
        .session
        .declare_publisher(keys.embeddings())
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .map_err(|e| anyhow::anyhow!("declare embeddings publisher: {e}"))?;

    let mut pool: Pool<FrameJob> = Pool::new(cfg.max_inflight);
    let mut next_id = 0u64;
    let timeout = Duration::from_secs_f64(cfg.job_timeout_s);
    let mut first_sent: Option<std::time::Instant> = None;
    let client: Client = svc.client();
    loop {
        let ev = tokio::select! {
            ev = rx.recv() => match ev { Some(ev) => ev, None => break },
            _ = svc.shutdown.wait() => break,
        };
        match ev {
            Event::Batch(b) => jobs_of(&b, cfg.frames_per_job, &mut next_id).into_iter().for_each(|j| pool.submit(j.job_id, j)),
            Event::Join(r) => {
                if pool.join(&r) {
                    tracing::info!(replica = %r, "labeller replica joined");
                }
            }
            Event::Leave(r) => {
                let n = pool.leave(&r);
                let _ = in_flight_gauge.remove_label_values(&[&r]);
                jobs_total.with_label_values(&["resent"]).inc_by(n as u64);
                figures.jobs_resent.fetch_add(n as u64, Ordering::Relaxed);
                tracing::warn!(replica = %r, resent = n, "labeller replica left; its jobs go to the others");
            }
            Event::Done { id, replica, result: Ok(e) } => match pool.complete(id) {
                Some(job) if answers(&job, &e) => {
                    publisher.put(encode(&e)).await.map_err(|e| anyhow::anyhow!("publish embeddings: {e}"))?;
                    jobs_total.with_label_values(&["done"]).inc();
                    frames_total.with_label_values(&[&replica]).inc_by(e.seqs.len() as u64);
                    figures.frames_published.fetch_add(e.seqs.len() as u64, Ordering::Relaxed);
                    figures.jobs_published.fetch_add(1, Ordering::Relaxed);
                    if let Some(t) = first_sent {
                        figures.busy_ms.store(t.elapsed().as_millis() as u64, Ordering::Relaxed);
                    }
                }
                Some(job) => {
                    tracing::warn!(job = id, %replica, "an answer that does not match its job; sending the job again");
                    jobs_total.with_label_values(&["mismatched"]).inc();
                    pool.submit(id, job);
                }
                None => {
                    jobs_total.with_label_values(&["stale"]).inc();
                    figures.stale_results.fetch_add(1, Ordering::Relaxed);
                }
            },
            Event::Done { id, replica, result: Err(e) } => {
                jobs_total.with_label_values(&["failed"]).inc();
                tracing::warn!(job = id, %replica, error = %e, "frame job failed; it goes back in the queue shortly");
                // The job stays counted at the replica for a moment, so a
                // replica that is going away is not sent it straight back.
                let t = tx.clone();
                tokio::spawn(async move {
                    tokio::time::sleep(Duration::from_millis(500)).await;
                    let _ = t.send(Event::Retry { id, replica });
                });
            }
            Event::Retry { id, replica } => {
                if pool.fail(id, &replica) {
                    jobs_total.with_label_values(&["resent"]).inc();
                    figures.jobs_resent.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        while let Some((replica, id, job)) = pool.next_dispatch() {
            first_sent.get_or_insert_with(std::time::Instant::now);
            let (client, key, t) = (client.clone(), keys.labeller_embed(&replica), tx.clone());
            tokio::spawn(async move {
                let result = client.ask::<_, FrameEmbeddings>(&key, &job, timeout).await.map_err(|e| e.to_string());
                let _ = t.send(Event::Done { id, replica, result });
            });
        }
        replicas_gauge.set(pool.replicas() as f64);
        queued_gauge.set(pool.queued() as f64);
        for (replica, jobs) in pool.loads() {
            in_flight_gauge.with_label_values(&[replica]).set(jobs as f64);
        }
        figures.replicas.store(pool.replicas() as u64, Ordering::Relaxed);
        figures.queued.store(pool.queued() as u64, Ordering::Relaxed);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use roved_proto::{Doubles, Floats, FrameState};

    fn states(actor: u32, episode: u64, seqs: std::ops::Range<u64>) -> StateBatch {
        let frames = seqs.map(|seq| FrameState { seq, state: Doubles(vec![seq as f64]) }).collect();
        StateBatch { actor, episode, scene: Doubles(vec![episode as f64; 2]), frames, learner_epoch: 0 }
    }

    #[test]
    fn batches_are_cut_by_size_with_fresh_ids_and_the_episode_scene() {
        let mut id = 10;
        let jobs = jobs_of(&states(2, 1, 0..5), 2, &mut id);
        let shape: Vec<(u64, u64, Vec<u64>)> = jobs.iter().map(|j| (j.job_id, j.episode, j.frames.iter().map(|f| f.seq).collect())).collect();
        assert_eq!(shape, [(10, 1, vec![0, 1]), (11, 1, vec![2, 3]), (12, 1, vec![4])]);
        assert_eq!(id, 13);
        assert!(jobs.iter().all(|j| j.actor == 2 && j.scene == Doubles(vec![1.0; 2]) && j.learner_epoch == 0));
        let stamped = StateBatch { learner_epoch: 42, ..states(2, 1, 0..3) };
        assert!(jobs_of(&stamped, 2, &mut 0).iter().all(|j| j.learner_epoch == 42), "jobs carry their steps' learner epoch");
        assert_eq!(jobs[0].frames[1].state, Doubles(vec![1.0]));
        assert!(jobs_of(&states(0, 0, 0..0), 2, &mut id).is_empty());
        assert_eq!(id, 13, "no ids used for an empty batch");
    }

    #[test]
    fn only_an_exact_answer_is_accepted() {
        let job = jobs_of(&states(0, 1, 4..6), 25, &mut 3).remove(0);
        let ok = FrameEmbeddings {
            job_id: 3,
            actor: 0,
            seqs: vec![4, 5],
            dim: 2,
            data: Floats(vec![1.0, 0.0, 0.0, 1.0]),
            replica: "r".into(),
            backbone: "roved".into(),
            learner_epoch: 0,
        };
        assert!(answers(&job, &ok));
        assert!(!answers(&job, &FrameEmbeddings { seqs: vec![5, 4], ..ok.clone() }));
        assert!(!answers(&job, &FrameEmbeddings { job_id: 4, ..ok.clone() }));
        assert!(!answers(&job, &FrameEmbeddings { learner_epoch: 1, ..ok.clone() }), "made for another learner");
        assert!(!answers(&job, &FrameEmbeddings { data: Floats(vec![1.0; 3]), ..ok }));
    }
}
