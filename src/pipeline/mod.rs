//! The tracker as a pipeline of stages (`pipeline.ron`, see [`crate::graph`]): capture,
//! patch-warp, one CCA stage per SFI (pose, upper face, mouth; `-fused` kinds warp their
//! own SFI), reference-update and sink.
//!
//! - [`messages`]: every message on a link — `#[repr(C)]`, `Copy`, fixed-size headers
//!   without pointers (ready to be iceoryx2 `ZeroCopySend` payloads), their slices, and
//!   the validation that never trusts a size written in a header.
//! - [`stages`]: the stage logic as plain structs, independent of the transport, thin
//!   over the tracker ([`crate::track::Tracker`]).
//! - [`stage`]: the [`stage::Stage`] trait: a stage kind written once, registered by the
//!   program that defines it ([`stage::register`]), and hosted by the runtime over either
//!   transport (`host`: a process over iceoryx2, a thread over crossbeam channels). The
//!   built-in [`sink`] and [`landmarks`] stages are written on it.
//! - [`inprocess`]: [`run_in_process`], one thread per stage over bounded crossbeam
//!   channels.
//! - [`ipc`]: the iceoryx2 0.10 shared-memory transport (run-id namespaced services,
//!   zero-copy frames whose headers are checked on receipt, typed messages, WaitSet-based
//!   waiting, dead-node cleanup); [`bench_ipc`]: its ping-pong baseline (`ipc-bench`).
//! - [`process`]: one stage as its own process (what every `stages/` executable runs) and
//!   the stage protocol; [`launcher`]: `facetrack run`, which starts one process per
//!   stage, waits for them, and gathers their [`profile`]s into report.json / trace.json.
//!
//! # Frame protocol
//!
//! For frame `t ≥ 1`: reference-update seeds `b(t−1)` to the first CCA stage; each CCA
//! stage first applies the reference update of frame `t − 1` (for `t ≥ 2`), then runs
//! its iterations (asking patch-warp for one patch per iteration, or warping the frame
//! itself when fused) and passes the state on; reference-update closes the frame exactly
//! as [`crate::track::Tracker::track`] does (lost check, residuals, `x̂` per SFI), sends
//! the reference updates and the final state, and seeds `t + 1` once that frame exists.
//! The per-frame states are therefore those of `facetrack track` (the equivalence test
//! compares them). Frame 0 trains every SFI and is written as the `init` row.
//!
//! With a [`landmarks`] stage and its report lag (`report_lag`, 2 in `pipeline.ron`),
//! reference-update sends the final state of frame `t − report_lag` when it closes frame
//! `t`, reported again with the drift correction's checks applied by then; after its last
//! frame the capture sends the frame count on `capture.end` ([`messages::EndMsg`]), and
//! reference-update then sends the ones it still holds.

pub mod bench_ipc;
pub mod control;
mod host;
pub mod inprocess;
pub mod ipc;
pub mod landmarks;
pub mod launcher;
pub mod messages;
pub mod process;
pub mod profile;
pub mod recovery;
pub mod sink;
pub mod stage;
pub mod stages;

pub use inprocess::{run_in_process, PipelineError, RunOptions, RunReport, StageReport};
pub use messages::{
    FinalStateMsg, FrameHeader, MessageError, PatchHeader, RefUpdateHeader, StateMsg,
};
pub use sink::{Sink, SinkStage};
pub use stages::{
    Capture, CcaStage, FrameRef, Patch, PatchWarp, Person, RefUpdate, ReferenceUpdate, StageError,
};

/// The overrides `facetrack run --input V --init I --out O` stands for in the graph
/// `text` (of `file`): the capture's `input`, every CCA stage's `init` and the sink's
/// `out`, each as `stage.param=value`, for the options given.
pub fn shorthand_overrides(
    text: &str,
    file: &str,
    input: Option<&std::path::Path>,
    init: Option<&str>,
    out: Option<&std::path::Path>,
) -> Result<Vec<String>, crate::graph::GraphError> {
    let parsed = crate::graph::parse_syntax(text, file)?;
    let mut overrides = Vec::new();
    for s in &parsed.stages {
        let kind = s.kind.as_deref().unwrap_or("");
        let shorthand = match kind {
            "capture" => input.map(|v| ("input", v.display().to_string())),
            "sink" => out.map(|v| ("out", v.display().to_string())),
            k if stages::sfi_of_kind(k).is_some() => init.map(|v| ("init", v.to_string())),
            _ => None,
        };
        if let Some((param, v)) = shorthand {
            overrides.push(format!("{}.{param}={v}", s.name));
        }
    }
    Ok(overrides)
}
