//! The `facetrack` command line.
fn main() {}
