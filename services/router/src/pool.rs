//! Spreading frame jobs over labeller replicas, free of messaging.
//!
//! Replicas join and leave (the wiring follows their Zenoh liveliness
//! tokens). Each job goes to the live replica with the fewest outstanding
//! jobs, at most `max_inflight` each, so that a slow replica gets less; the
//! rest wait here in order. When a replica leaves or a job fails, its jobs
//! go back to the front of the queue. The first result of a job is the
//! one kept: a late answer for a job already done is refused, so every
//! job's result is passed on exactly once.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};

pub struct Pool<J> {
    max_inflight: usize,
    /// Live replicas and the jobs each has in flight.
    replicas: BTreeMap<String, BTreeSet<u64>>,
    /// Jobs per replica handed out so far (ties go to the least used).
    handed: HashMap<String, u64>,
    queue: VecDeque<(u64, J)>,
    inflight: HashMap<u64, (String, J)>,
}

impl<J: Clone> Pool<J> {
    pub fn new(max_inflight: usize) -> Self {
        assert!(max_inflight > 0, "max_inflight must be positive");
        Pool { max_inflight, replicas: BTreeMap::new(), handed: HashMap::new(), queue: VecDeque::new(), inflight: HashMap::new() }
    }

    /// A replica came up; false if it was known.
    pub fn join(&mut self, replica: &str) -> bool {
        if self.replicas.contains_key(replica) {
            return false;
        }
        self.replicas.insert(replica.to_string(), BTreeSet::new());
        true
    }

    /// A replica went away: its in-flight jobs go back to the front of the
    /// queue, oldest first. Returns how many.
    pub fn leave(&mut self, replica: &str) -> usize {
        let Some(jobs) = self.replicas.remove(replica) else { return 0 };
        for id in jobs.iter().rev() {
            if let Some((_, job)) = self.inflight.remove(id) {
                self.queue.push_front((*id, job));
            }
        }
        jobs.len()
    }

    /// A new job, at the back of the queue.
    pub fn submit(&mut self, id: u64, job: J) {
        self.queue.push_back((id, job));
    }

    /// The next job to send and where: the queue's front to the replica
    /// with the fewest outstanding jobs below `max_inflight` (ties: fewest
    /// handed out, then name). `None` if the queue is empty or every
    /// replica is full.
    pub fn next_dispatch(&mut self) -> Option<(String, u64, J)> {
        if self.queue.is_empty() {
            return None;
        }
        let replica = self
            .replicas
            .iter()
            .filter(|(_, jobs)| jobs.len() < self.max_inflight)
            .min_by_key(|(name, jobs)| (jobs.len(), self.handed.get(*name).copied().unwrap_or(0), (*name).clone()))
            .map(|(name, _)| name.clone())?;
        let (id, job) = self.queue.pop_front()?;
        self.replicas.get_mut(&replica).expect("chosen replica is live").insert(id);
        *self.handed.entry(replica.clone()).or_default() += 1;
        self.inflight.insert(id, (replica.clone(), job.clone()));
        Some((replica, id, job))
    }

    /// A result for job `id` came in: the job, if this is its first
    /// result (wherever the job is now: in flight at any replica, or back
    /// in the queue); `None` for a job already done or never known.
    pub fn complete(&mut self, id: u64) -> Option<J> {
        if let Some((replica, job)) = self.inflight.remove(&id) {
            if let Some(jobs) = self.replicas.get_mut(&replica) {
                jobs.remove(&id);
            }
            return Some(job);
        }
        let pos = self.queue.iter().position(|(q, _)| *q == id)?;
        self.queue.remove(pos).map(|(_, job)| job)
    }

    /// Job `id` failed at `replica` (error reply, timeout): back to the
    /// front of the queue if it was still that replica's. Returns whether.
    pub fn fail(&mut self, id: u64, replica: &str) -> bool {
        match self.inflight.get(&id) {
            Some((r, _)) if r == replica => {
                let (_, job) = self.inflight.remove(&id).expect("present");
                if let Some(jobs) = self.replicas.get_mut(replica) {
                    jobs.remove(&id);
                }
                self.queue.push_front((id, job));
                true
            }
            _ => false,
        }
    }

    pub fn replicas(&self) -> usize {
        self.replicas.len()
    }

    pub fn queued(&self) -> usize {
        self.queue.len()
    }

    pub fn in_flight(&self) -> usize {
        self.inflight.len()
    }

    /// Jobs in flight at `replica`.
    pub fn outstanding(&self, replica: &str) -> usize {
        self.replicas.get(replica).map_or(0, |j| j.len())
    }

    /// Every live replica with its jobs in flight, by name.
    pub fn loads(&self) -> impl Iterator<Item = (&str, usize)> {
        self.replicas.iter().map(|(name, jobs)| (name.as_str(), jobs.len()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drain(p: &mut Pool<u64>) -> Vec<(String, u64)> {
        std::iter::from_fn(|| p.next_dispatch().map(|(r, id, _)| (r, id))).collect()
    }

    #[test]
    fn jobs_go_to_the_least_loaded_replica_up_to_the_limit() {
        let mut p = Pool::new(2);
        assert!(p.join("a") && p.join("b") && !p.join("a"));
        for id in 0..6 {
            p.submit(id, id);
        }
        let sent = drain(&mut p);
        assert_eq!(sent, [("a".into(), 0), ("b".into(), 1), ("a".into(), 2), ("b".into(), 3)]);
        assert_eq!((p.queued(), p.in_flight()), (2, 4));
        // b finishes one: the next job goes to b, the less loaded.
        assert_eq!(p.complete(3), Some(3));
        assert_eq!(drain(&mut p), [("b".into(), 4)]);
        assert_eq!((p.outstanding("a"), p.outstanding("b")), (2, 2));
        assert_eq!(p.loads().collect::<Vec<_>>(), [("a", 2), ("b", 2)]);
    }

    #[test]
    fn a_leaving_replicas_jobs_are_sent_again_first_and_done_once() {
        let mut p = Pool::new(2);
        p.join("a");
        p.join("b");
        for id in 0..5 {
            p.submit(id, id * 10);
        }
        drain(&mut p); // a: 0, 2; b: 1, 3; queued: 4
        assert_eq!(p.leave("a"), 2);
        assert_eq!(p.replicas(), 1);
        assert_eq!(p.complete(1), Some(10));
        // The lost jobs come before the newer one, in their order.
        assert_eq!(drain(&mut p), [("b".into(), 0)]);
        assert_eq!(p.complete(3), Some(30));
        assert_eq!(drain(&mut p), [("b".into(), 2)]);
        // A result from the dead replica for job 0 after it was re-sent: the
        // first result is kept, the second refused.
        assert_eq!(p.complete(0), Some(0));
        assert_eq!(p.complete(0), None);
        assert_eq!(p.complete(2), Some(20));
        assert_eq!(drain(&mut p), [("b".into(), 4)]);
        assert_eq!(p.complete(4), Some(40));
        assert_eq!((p.queued(), p.in_flight()), (0, 0));
        assert_eq!(p.complete(99), None);
    }

    #[test]
    fn a_queued_job_can_be_completed_by_a_late_answer() {
        let mut p = Pool::new(1);
        p.join("a");
        p.submit(7, 70);
        drain(&mut p);
        p.leave("a"); // 7 back in the queue, no replica
        assert_eq!(p.next_dispatch(), None);
        assert_eq!(p.complete(7), Some(70), "a's answer arrived after all");
        p.join("b");
        assert_eq!(p.next_dispatch(), None, "nothing left to do");
    }

    #[test]
    fn failures_requeue_only_the_replicas_own_job() {
        let mut p = Pool::new(1);
        p.join("a");
        p.join("b");
        p.submit(1, 1);
        p.submit(2, 2);
        drain(&mut p); // a: 1, b: 2
        assert!(!p.fail(1, "b"), "job 1 is a's");
        assert!(p.fail(1, "a"));
        assert!(!p.fail(1, "a"), "already requeued");
        assert_eq!(drain(&mut p), [("a".into(), 1)]);
        // Without replicas jobs wait.
        p.leave("a");
        p.leave("b");
        p.submit(3, 3);
        assert_eq!(p.next_dispatch(), None);
        assert_eq!(p.queued(), 3);
    }
}
