//! Fleet operations of exo: the one-command demo ([`plan`] what a run is, [`demo`] runs it,
//! [`report`] reads its store back and never imports [`demo`]) and the child-process
//! helpers it shares with the load benchmark and the fleet tests ([`procs`]). The router and
//! the access-control rules are the `exo-router` crate.

#![warn(missing_docs)]

pub mod demo;
pub mod plan;
pub mod procs;
pub mod report;
