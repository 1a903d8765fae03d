pub mod bench;
pub mod demo;
pub mod listen;
pub mod run;
