//! placeholder: the loopback OpenAI-compatible test server
