//! The agent on each exoskeleton.
//!
//! * [`agent`]: the agent: the real-time loop thread, the I/O thread (Zenoh, outbox, status)
//!   and the updater thread (verified, canaried model and template updates).
//! * [`source`]: sample sources (simulator, dataset or CSV replay) behind one trait.
//! * [`spool`]: the outbox of `ImuBatch`es, deleted only once acknowledged.
//! * [`update`]: verification, contract and canary of updates.
//! * [`checks`]: validation of every input sample and every model output.
//! * [`core`]: one tick of the real-time loop: checks, window, model, fallback, events, planner.
//! * [`window`]: the model's ring window of the last L samples (no allocation per push).
//! * [`tbe`]: time-based phase estimation from a causal peak detector (the fallback) and the
//!   paper's gait-event rule.
//! * [`template`]: the fleet's prior templates θ(φ) (the builders are `exo_gait::templates`).
//! * [`model`]: the ONNX phase model run by tract on one reusable state.
//! * [`rtalloc`]: the global allocator that recycles the loop thread's blocks (tract's tensors),
//!   so that a tick makes no call into the system allocator after warm-up.
//! * [`linear`]: the Transformer's linear layers as packed-weight tile kernels (AVX-512/AVX2).
//! * `stream` (internal): the TCTST embedding's convolutions one new column per sample, with
//!   the rest of the graph in tract.
//! * `slidingmax` (internal): the peak channels' sliding maximum as one tract op in place of
//!   the export's gather of every window position.

#![warn(missing_docs)]

pub mod agent;
pub mod checks;
pub mod core;
pub mod linear;
pub mod model;
mod rowsoftmax;
pub mod rtalloc;
mod slidingmax;
pub mod source;
pub mod spool;
pub mod stepwise;
mod stream;
pub mod tbe;
pub mod template;
pub mod update;
pub mod window;
