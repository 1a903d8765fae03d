//! The inference engine: everything that runs an ONNX graph on the device, and the only part
//! of the agent that knows tract (`tests/tests/deps.rs` checks that no other edge source
//! names it).
//!
//! * [`model`]: the phase model, loaded and optimised once, run every tick on one reusable
//!   state.
//! * `stream` (internal): the embedding's convolutions one new column per sample, with the rest
//!   of the graph in tract.
//! * [`linear`]: the Transformer's linear layers as packed-weight tile kernels (AVX-512/AVX2),
//!   put in place of tract's products.
//! * `rowsoftmax` (internal): the attention's softmax as one op over rows.
//! * `slidingmax` (internal): the peak channels' sliding maximum as one op in place of the
//!   export's gather of every window position.
//! * [`stride`]: the step-wise planner's predictor (planner thread).

pub mod linear;
pub mod model;
mod rowsoftmax;
mod slidingmax;
mod stream;
pub mod stride;
