//! The `capture` stage process: a thin main over
//! [`facetrack::pipeline::process`], which documents the command line and the protocol.
fn main() -> std::process::ExitCode {
    facetrack::pipeline::process::stage_main(&["capture"])
}
