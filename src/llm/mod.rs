//! The LLM gateway: every LLM/MLLM call of the system goes through it.

pub mod mock;
