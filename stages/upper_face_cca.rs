//! The `upper-face-cca` stage process (also runs the `upper-face-cca-fused` kind): a thin main over
//! [`facetrack::pipeline::process`], which documents the command line and the protocol.
fn main() -> std::process::ExitCode {
    facetrack::pipeline::process::stage_main(&["upper-face-cca", "upper-face-cca-fused"])
}
