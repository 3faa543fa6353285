//! Pieces of the vision-language embedding (VLE) models of ROVED (paper
//! Sec. III, Eq. 3-4): here, the CLIP byte-pair tokenizer that CLIP, LIV
//! and DecisionNCE share ([`tokenizer::ClipTokenizer`]).

pub mod tokenizer;

pub use tokenizer::{ClipTokenizer, TokenizerError, CONTEXT_LENGTH};
