//! Models FlexVLN runs locally, on the CPU, with ONNX Runtime (through `ort`, which loads
//! the ONNX Runtime shared library at run time; `bash scripts/setup_models.sh` installs it
//! and the model files under `models/`).
//!
//! - [`embedding`]: all-MiniLM-L6-v2 sentence embeddings, for the Object Locator's ranking
//!   of the annotated objects by similarity to the target phrase.
//! - [`wordpiece`]: the BERT uncased WordPiece tokenizer those embeddings need.

pub mod embedding;
pub mod wordpiece;
