//! The Zenoh router of a site or the cloud ([`serve`]) and the access-control rules of a
//! fleet ([`acl`]). This crate links Zenoh and the wire schemas only: what a router host runs
//! carries no model runtime, no embedded Python, no analytics engine and no solver
//! (`tests/deps.rs` checks the dependency tree).

#![warn(missing_docs)]

pub mod acl;
pub mod serve;
