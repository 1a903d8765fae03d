//! Fleet operations of exo: the Zenoh router of a site or the cloud ([`router`]), the
//! one-command demo ([`demo`], [`report`]), the access-control rules of a fleet ([`acl`]) and
//! the child-process helpers they share ([`procs`]).

#![warn(missing_docs)]

pub mod acl;
pub mod demo;
pub mod procs;
pub mod report;
pub mod router;
