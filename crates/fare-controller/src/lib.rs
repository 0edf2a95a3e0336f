//! FaRe recovery controller as pure, synchronous logic: trigger, anchor retrieval, hypothesis scoring (issue 2).
//!
//! Not implemented yet: this crate is a placeholder in the workspace skeleton.
