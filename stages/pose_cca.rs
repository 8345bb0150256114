//! The `pose-cca` stage process (also runs the `pose-cca-fused` kind): a thin main over
//! [`facetrack::pipeline::process`], which documents the command line and the protocol.
fn main() -> std::process::ExitCode {
    facetrack::pipeline::process::stage_main(&["pose-cca", "pose-cca-fused"])
}
