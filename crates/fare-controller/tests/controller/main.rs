//! fare-controller's integration tests, one binary (one link instead of nine): the paper's
//! scenarios, its ablation tables, property tests against a reference implementation, bad
//! inputs, proprioception and replay. The helpers they share are in [`common`].

mod common;

mod ablations;
mod bad_inputs;
mod properties;
mod properties_reference;
mod proprioception;
mod replay;
mod scenarios_anchor;
mod scenarios_choice;
mod scenarios_trigger;
