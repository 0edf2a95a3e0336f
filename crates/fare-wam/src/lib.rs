//! LingBot-VA world-action transformer in candle: config, loader, forward pass, sampler, snapshot-able chunked KV cache (issue 4).
//!
//! Not implemented yet: this crate is a placeholder in the workspace skeleton.
