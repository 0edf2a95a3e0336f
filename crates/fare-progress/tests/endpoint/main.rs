//! fare-progress against in-process fake OpenAI-compatible endpoints on 127.0.0.1:0.
//!
//! One test binary for the four suites, so that the fake server (`support`) and the client
//! it drives are compiled and linked once rather than once per file:
//! - `openai`: the `openai` backend against a fake that checks every request;
//! - `hung_endpoint`: an endpoint that accepts connections and never answers;
//! - `probe`: `progress_probe`, what `fare progress-probe` runs;
//! - `response_size`: the cap on the response body (`max_response_bytes`).

mod hung_endpoint;
mod openai;
mod probe;
mod response_size;
mod support;
