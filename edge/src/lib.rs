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
//! * [`engine`]: the inference engine, the only part that knows tract: the phase model on one
//!   reusable state, its streamed convolutions, the linear-layer tile kernels, the softmax and
//!   sliding-maximum ops, the step-wise predictor.
//! * [`stepwise`]: the step-wise planner's stride history (loop thread) and its plans.
//! * [`rtalloc`]: the global allocator that recycles the loop thread's blocks (tract's tensors),
//!   so that a tick makes no call into the system allocator after warm-up.

#![warn(missing_docs)]

pub mod agent;
pub mod checks;
pub mod core;
pub mod engine;
pub mod rtalloc;
pub mod source;
pub mod spool;
pub mod stepwise;
pub mod tbe;
pub mod template;
pub mod update;
pub mod window;
