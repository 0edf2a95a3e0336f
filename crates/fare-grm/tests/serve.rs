//! fare-grm end to end: model folders written here with deterministic random weights, the
//! server on 127.0.0.1:0, fare-progress's real `openai` client against it, hand-made
//! requests (good and malformed), and the loader's errors.

#[path = "serve/support.rs"]
mod support;

#[path = "serve/loading.rs"]
mod loading;
#[path = "serve/malformed.rs"]
mod malformed;
#[path = "serve/roundtrip.rs"]
mod roundtrip;
