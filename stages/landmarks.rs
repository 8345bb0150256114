//! The `landmarks` stage process (the drift correction's checks): a thin main over
//! [`facetrack::pipeline::process`]; the stage is [`facetrack::pipeline::landmarks`], on
//! the stage runtime.
fn main() -> std::process::ExitCode {
    facetrack::pipeline::process::stage_main(&["landmarks"])
}
