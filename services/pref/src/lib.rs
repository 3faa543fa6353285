//! Preference maths on plain numbers, shared by the learner, the labeller
//! and the VLE report (paper Sec. III and IV):
//!
//! - [`bt`]: the Bradley-Terry model of one segment pair (Eq. 1) and its
//!   cross-entropy loss with its gradient (Eq. 2);
//! - [`vle`]: the VLE reward of a frame (Eq. 3, and Eq. 5 once the
//!   embeddings are adapted) and the VLE label of a pair from its segment
//!   returns (Eq. 4);
//! - [`filter`]: ROVED's selection of VLE labels (the KL bound and the two
//!   thresholds, Eq. 7-9): trusted, flipped or uncertain.
//!
//! A label is carried as y(1), the probability mass on the right segment
//! sigma_1: 1 (sigma_1 preferred), 0 (sigma_0 preferred) or 0.5 (a tie).

pub mod bt;
pub mod filter;
pub mod vle;
