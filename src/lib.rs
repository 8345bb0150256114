//! facetrack: monocular 3D head pose and facial animation tracking.
//!
//! The library follows the paper "Linear tracking of pose and facial features"
//! (Ybáñez Zepeda, Davoine, Charbit) in its order: [`model`] (Candide-3 and its geometry),
//! [`warp`] (shape-free image patches), [`cca`] (the linear map G), [`track`] (the
//! iterative tracker). Around them: [`frame`] (pixels), [`io`] (file formats), [`eval`]
//! (accuracy against ground truth), [`synth`] (ground-truth sequences), [`video`]
//! (OpenCV I/O, feature `video`).
#![warn(missing_docs)]

pub mod frame;
pub mod model;
