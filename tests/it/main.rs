//! The one integration-test binary (modules link once).
#![allow(clippy::unwrap_used)] // test code: a panic is the failure report

mod alarms;
mod alloc;
mod api;
mod batch;
mod can_codec;
mod can_interop;
mod can_line;
mod cascade;
mod cli;
mod control_vectors;
mod disturbances;
mod e2e;
mod gpc_props;
mod helpers;
mod historian;
mod plant_physics;
mod qp_vs_clarabel;
mod rls_props;
mod robust_props;
mod runner;
mod scenarios;
