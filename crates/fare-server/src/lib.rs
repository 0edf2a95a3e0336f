//! Engine (owns the model and session states), session actors, tonic services, error-to-Status mapping (issue 6).
//!
//! Not implemented yet: this crate is a placeholder in the workspace skeleton.
