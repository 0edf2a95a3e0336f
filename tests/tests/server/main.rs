//! The fare server end to end, over real gRPC on 127.0.0.1:0, in one test binary (each of
//! these used to be its own, and each linked the whole server):
//! - `e2e`: the server's plumbing (limits, streams, resumption, auth, shutdown) on the test
//!   doubles of `fare_server::testing`;
//! - `hardening_front`: the front end against hostile or unlucky clients (test doubles);
//! - `model`: `fare serve`'s real pipeline, nothing doubled (the `tiny` preset);
//! - `bench_effect`: `fare-lab bench-effect` on the committed bench checkpoint;
//! - `history_forms`: the cache fare builds for each history form (Continue, Prefix, Reset)
//!   holds what the trainer trains the committed bench checkpoint on;
//! - `architecture`: ARCHITECTURE.md's crate list against every `Cargo.toml`;
//! - `edge`: the limits of both ports (gRPC and websocket: connection caps, timeouts; the
//!   websocket's origins and decoder budget).

mod architecture;
mod bench_effect;
mod e2e;
mod edge;
mod hardening_front;
mod history_forms;
mod model;
