//! Host tools for `autoscaler`: the f32 reference, weight conversion, and the `autoscaler` CLI's
//! building blocks (formats, matching, evaluation, pictures).

pub mod atomic;
pub mod blob;
pub mod calibrate;
pub mod cli;
pub mod convert;
pub mod evaluate;
pub mod fidelity;
pub mod flow;
pub mod flow_io;
pub mod identity;
pub mod matching;
pub mod model_file;
pub mod npy;
pub mod quantize;
pub mod reference;
pub mod resample;
pub mod viz;
