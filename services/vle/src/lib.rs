//! Pieces of the vision-language embedding (VLE) models of ROVED (paper
//! Sec. III, Eq. 3-4): here, the CLIP byte-pair tokenizer that CLIP, LIV
//! and DecisionNCE share ([`tokenizer::ClipTokenizer`]), and CLIP ViT in the
//! Hugging Face layout ([`clip::HfClip`]) with its image preprocessing
//! ([`preprocess`]), and CLIP's modified ResNet image tower of RN50, LIV and
//! DecisionNCE ([`rn50::ModifiedResNet`]), and the pretrained sentence
//! encoder all-MiniLM-L6-v2 ([`minilm::SentenceEncoder`]); and ROVED's
//! trainable adapters on top of any backbone ([`adapters::Adapters`]).

pub mod adapters;
pub mod backbone;
pub mod clip;
pub mod minilm;
pub mod own;
pub mod preprocess;
pub mod pretrain;
pub mod rn50;
pub mod tokenizer;

pub use backbone::{load, Backbone, BackboneSpec, Clip};
pub use own::RovedVle;
pub mod tasks;
pub use clip::{BackboneError, HfClip};
pub use tokenizer::{ClipTokenizer, TokenizerError, CONTEXT_LENGTH};
