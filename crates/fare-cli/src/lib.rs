//! The library half of the `fare` binary: the synthetic robot and the demo client, kept
//! here so the end-to-end tests can drive a server with them.
//!
//! # Layout
//! - [`sim`]: a kinematic two-arm simulator rendering the camera views.
//! - [`demo`]: `fare demo`, streaming an episode of the simulator to a server.

pub mod demo;
pub mod sim;
