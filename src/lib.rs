//! facetrack: monocular 3D head pose and facial animation tracking.
//!
//! The library follows the paper "Linear tracking of pose and facial features"
//! (Ybáñez Zepeda, Davoine, Charbit) in its order: [`model`] (Candide-3 and its geometry),
//! [`warp`] (shape-free image patches), [`cca`] (the linear map G), [`track`] (the
//! iterative tracker). Around them: [`frame`] (pixels), [`io`] (file formats), [`fit`]
//! (fitting the model to 68 landmarks), [`eval`] (accuracy against ground truth),
//! [`landmarks`] (dlib's 68-point shape predictor, inference in Rust),
//! [`synth`] (ground-truth sequences), [`video`] (OpenCV I/O, feature `video`),
//! [`app`] (the commands of the `facetrack` binary), and [`graph`] (the `pipeline.ron`
//! schema and its validator, for the multi-process pipeline), [`pipeline`] (the stages of
//! that pipeline and their in-process runner, feature `video`).
#![warn(missing_docs)]

#[cfg(feature = "video")]
pub mod app;
pub mod cca;
mod dispatch;
pub mod eval;
pub mod fit;
pub mod frame;
pub mod graph;
pub mod io;
pub mod landmarks;
pub mod model;
#[cfg(feature = "video")]
pub mod pipeline;
pub mod plot;
pub mod rng;
pub mod synth;
pub mod track;
#[cfg(feature = "video")]
pub mod video;
pub mod warp;
