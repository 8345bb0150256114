//! The `mouth-cca` stage process (also runs the `mouth-cca-fused` kind): a thin main over
//! [`facetrack::pipeline::process`], which documents the command line and the protocol.
fn main() -> std::process::ExitCode {
    facetrack::pipeline::process::stage_main(&["mouth-cca", "mouth-cca-fused"])
}
