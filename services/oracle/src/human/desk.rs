//! The labelling desk of the human oracle, free of HTTP: the pairs waiting
//! for a person, who is looking at which, the answers still within their
//! undo window, and the answers released to the gateway.
//!
//! - A pair is shown to one labeller at a time: [`Desk::next`] claims the
//!   oldest pair nobody holds (or whose claim has lapsed), so several
//!   people can label at once without doing the same pair twice.
//! - A pair is answered once: a second answer, by anyone, is refused.
//! - An answer stays undoable for `undo` (the labeller's last answer only);
//!   [`Desk::release`] hands answers older than that to the gateway, where
//!   they are charged.

use roved_proto::{OracleOutcome, Preference};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use tokio::sync::oneshot;

/// What a person can answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Choice {
    Left,
    Right,
    Equal,
    /// Can't tell: a skipped label (charged, not trained on).
    Unsure,
}

impl Choice {
    pub fn parse(s: &str) -> Option<Choice> {
        Some(match s {
            "left" => Choice::Left,
            "right" => Choice::Right,
            "equal" => Choice::Equal,
            "unsure" => Choice::Unsure,
            _ => return None,
        })
    }

    pub fn outcome(self) -> OracleOutcome {
        match self {
            Choice::Left => OracleOutcome::Answered(Preference::Left),
            Choice::Right => OracleOutcome::Answered(Preference::Right),
            Choice::Equal => OracleOutcome::Answered(Preference::Equal),
            Choice::Unsure => OracleOutcome::Skipped,
        }
    }
}

/// Why the desk refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DeskError {
    #[error("no such pair is waiting")]
    NotFound,
    #[error("the pair is already answered")]
    Answered,
    #[error("another labeller holds the pair")]
    HeldByOther,
    #[error("nothing to undo")]
    NothingToUndo,
}

#[derive(Debug)]
enum State {
    Waiting,
    Claimed { by: String, until: Instant },
    Answered { by: String, choice: Choice, release_at: Instant },
}

/// One pair at the desk: its frames (PNG, per side) and where its answer
/// goes.
struct Item {
    pair_id: u64,
    frames: [Vec<Vec<u8>>; 2],
    state: State,
    reply: Option<oneshot::Sender<OracleOutcome>>,
}

/// A pair as a labeller sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Shown {
    pub id: u64,
    pub pair_id: u64,
    /// Frames per side.
    pub frames: [usize; 2],
}

pub struct Desk {
    items: BTreeMap<u64, Item>,
    next_id: u64,
    claim: Duration,
    undo: Duration,
    /// Answers released to the gateway since start.
    pub released: u64,
}

impl Desk {
    /// `claim`: how long a pair shown to one labeller is kept from the
    /// others; `undo`: how long an answer can be taken back.
    pub fn new(claim: Duration, undo: Duration) -> Self {
        Desk { items: BTreeMap::new(), next_id: 0, claim, undo, released: 0 }
    }

    /// Puts a pair on the desk; its answer comes on the receiver (dropped
    /// unanswered if the desk is).
    pub fn offer(&mut self, pair_id: u64, frames: [Vec<Vec<u8>>; 2]) -> oneshot::Receiver<OracleOutcome> {
        let (tx, rx) = oneshot::channel();
        self.items.insert(self.next_id, Item { pair_id, frames, state: State::Waiting, reply: Some(tx) });
        self.next_id += 1;
        rx
    }

    /// Takes back the pairs whose asker stopped waiting (a request given
    /// up): they are no longer shown.
    pub fn forget_abandoned(&mut self) {
        self.items.retain(|_, it| it.reply.as_ref().is_some_and(|r| !r.is_closed()));
    }

    /// The pair for `who` to label: the one it holds, else the oldest pair
    /// nobody holds, which it then holds until `now + claim`.
    pub fn next(&mut self, who: &str, now: Instant) -> Option<Shown> {
        self.forget_abandoned();
        let free = |s: &State| match s {
            State::Waiting => true,
            State::Claimed { by, until } => by == who || *until <= now,
            State::Answered { .. } => false,
        };
        let mine = self.items.iter().find(|(_, it)| matches!(&it.state, State::Claimed { by, until } if by == who && *until > now)).map(|(id, _)| *id);
        let id = mine.or_else(|| self.items.iter().find(|(_, it)| free(&it.state)).map(|(id, _)| *id))?;
        let it = self.items.get_mut(&id)?;
        it.state = State::Claimed { by: who.to_string(), until: now + self.claim };
        Some(Shown { id, pair_id: it.pair_id, frames: [it.frames[0].len(), it.frames[1].len()] })
    }

    /// `who` answers pair `id`.
    pub fn answer(&mut self, who: &str, id: u64, choice: Choice, now: Instant) -> Result<(), DeskError> {
        let it = self.items.get_mut(&id).ok_or(DeskError::NotFound)?;
        match &it.state {
            State::Answered { .. } => return Err(DeskError::Answered),
            State::Claimed { by, until } if by != who && *until > now => return Err(DeskError::HeldByOther),
            _ => {}
        }
        it.state = State::Answered { by: who.to_string(), choice, release_at: now + self.undo };
        Ok(())
    }

    /// Takes back `who`'s newest answer still within its undo window; the
    /// pair is `who`'s to answer again. Returns its id.
    pub fn undo(&mut self, who: &str, now: Instant) -> Result<u64, DeskError> {
        let newest = self
            .items
            .iter()
            .filter_map(|(id, it)| match &it.state {
                State::Answered { by, release_at, .. } if by == who && *release_at > now => Some((*release_at, *id)),
                _ => None,
            })
            .max()
            .map(|(_, id)| id)
            .ok_or(DeskError::NothingToUndo)?;
        let it = self.items.get_mut(&newest).ok_or(DeskError::NothingToUndo)?;
        it.state = State::Claimed { by: who.to_string(), until: now + self.claim };
        Ok(newest)
    }

    /// Hands every answer whose undo window has passed to its asker.
    pub fn release(&mut self, now: Instant) -> usize {
        let due: Vec<u64> =
            self.items.iter().filter(|(_, it)| matches!(it.state, State::Answered { release_at, .. } if release_at <= now)).map(|(id, _)| *id).collect();
        for id in &due {
            if let Some(mut it) = self.items.remove(id) {
                if let (State::Answered { choice, .. }, Some(tx)) = (&it.state, it.reply.take()) {
                    let _ = tx.send(choice.outcome());
                    self.released += 1;
                }
            }
        }
        due.len()
    }

    /// Frame `k` of `side` (0 left, 1 right) of pair `id`, PNG.
    pub fn frame(&self, id: u64, side: usize, k: usize) -> Option<&[u8]> {
        self.items.get(&id)?.frames.get(side)?.get(k).map(Vec::as_slice)
    }

    /// Pairs waiting or held (not yet answered), and answers in their undo
    /// window.
    pub fn counts(&self) -> (usize, usize) {
        let held = self.items.values().filter(|it| matches!(it.state, State::Answered { .. })).count();
        (self.items.len() - held, held)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn desk() -> Desk {
        Desk::new(Duration::from_secs(60), Duration::from_secs(10))
    }

    fn frames() -> [Vec<Vec<u8>>; 2] {
        [vec![b"l0".to_vec(), b"l1".to_vec()], vec![b"r0".to_vec()]]
    }

    #[test]
    fn two_labellers_get_different_pairs_and_a_pair_is_answered_once() {
        let (mut d, t0) = (desk(), Instant::now());
        let (_a, _b) = (d.offer(10, frames()), d.offer(11, frames()));
        let ann = d.next("ann", t0).unwrap();
        let bob = d.next("bob", t0).unwrap();
        assert_eq!((ann.pair_id, bob.pair_id, ann.frames), (10, 11, [2, 1]));
        assert_eq!(d.next("ann", t0).unwrap().id, ann.id, "a labeller keeps the pair it holds");
        assert_eq!(d.next("cid", t0), None, "both are held");
        assert_eq!(d.answer("bob", ann.id, Choice::Left, t0), Err(DeskError::HeldByOther));
        d.answer("ann", ann.id, Choice::Left, t0).unwrap();
        assert_eq!(d.answer("ann", ann.id, Choice::Right, t0), Err(DeskError::Answered));
        assert_eq!(d.answer("bob", 99, Choice::Right, t0), Err(DeskError::NotFound));
        assert_eq!(d.counts(), (1, 1));
    }

    #[test]
    fn a_lapsed_claim_passes_the_pair_to_another_labeller() {
        let (mut d, t0) = (desk(), Instant::now());
        let _rx = d.offer(10, frames());
        let shown = d.next("ann", t0).unwrap();
        assert_eq!(d.next("bob", t0 + Duration::from_secs(30)), None);
        assert_eq!(d.next("bob", t0 + Duration::from_secs(61)).map(|s| s.id), Some(shown.id));
        d.answer("bob", shown.id, Choice::Right, t0 + Duration::from_secs(62)).unwrap();
    }

    #[test]
    fn answers_reach_the_asker_after_the_undo_window_and_an_undone_one_is_asked_again() {
        let (mut d, t0) = (desk(), Instant::now());
        let (mut first, mut second) = (d.offer(10, frames()), d.offer(11, frames()));
        let a = d.next("ann", t0).unwrap();
        d.answer("ann", a.id, Choice::Left, t0).unwrap();
        let b = d.next("ann", t0).unwrap();
        d.answer("ann", b.id, Choice::Unsure, t0 + Duration::from_secs(1)).unwrap();
        assert_eq!(d.undo("ann", t0 + Duration::from_secs(2)), Ok(b.id), "the newest answer");
        assert_eq!(d.next("ann", t0 + Duration::from_secs(2)).unwrap().id, b.id, "back to its labeller");
        d.answer("ann", b.id, Choice::Equal, t0 + Duration::from_secs(3)).unwrap();
        assert_eq!(d.release(t0 + Duration::from_secs(5)), 0, "still undoable");
        assert!(first.try_recv().is_err());
        assert_eq!(d.release(t0 + Duration::from_secs(10)), 1);
        assert_eq!(first.try_recv(), Ok(OracleOutcome::Answered(Preference::Left)));
        assert_eq!(d.undo("ann", t0 + Duration::from_secs(11)), Ok(b.id), "the last one left");
        d.answer("ann", b.id, Choice::Unsure, t0 + Duration::from_secs(11)).unwrap();
        assert_eq!(d.release(t0 + Duration::from_secs(21)), 1);
        assert_eq!(second.try_recv(), Ok(OracleOutcome::Skipped), "can't tell: skipped");
        assert_eq!(d.undo("ann", t0 + Duration::from_secs(22)), Err(DeskError::NothingToUndo), "released answers are final");
        assert_eq!((d.released, d.counts()), (2, (0, 0)));
    }

    #[test]
    fn a_pair_whose_asker_gave_up_is_no_longer_shown() {
        let (mut d, t0) = (desk(), Instant::now());
        let rx = d.offer(10, frames());
        let _kept = d.offer(11, frames());
        drop(rx);
        assert_eq!(d.next("ann", t0).unwrap().pair_id, 11);
        assert_eq!(d.frame(0, 0, 0), None, "its frames are gone");
        assert_eq!(d.frame(1, 0, 1), Some(&b"l1"[..]));
        assert_eq!(d.frame(1, 1, 1), None);
        assert_eq!(Choice::parse("sideways"), None);
    }
}
