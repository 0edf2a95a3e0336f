//! Progress-model backends: OpenAI-compatible GRM client, goal-image distance, client-reported, none (issue 5).
//!
//! Not implemented yet: this crate is a placeholder in the workspace skeleton.
