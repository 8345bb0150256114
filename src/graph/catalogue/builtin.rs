//! The built-in stage kinds, declared once: their ports and parameters with defaults
//! and documentation ([`KINDS`]).
//!
//! | kind | inputs | outputs | params |
//! | --- | --- | --- | --- |
//! | `capture` | `done: FinalState` (optional feedback) | `frames: Frame` | `input` Path (required), `pacing` Enum (`as-fast-as-possible`), `width`/`height` Int, `fps` Float, `max_frames` Int, `preload` Bool (false), `max_in_flight` Int (2) |
//! | `patch-warp` | `frames: Frame`, `requests: State` (many) | `patches: Patch` | `model` Path |
//! | `pose-cca`, `upper-face-cca`, `mouth-cca` | `state: State`, `patches: Patch`, `reference: RefUpdate` (optional) | `state: State`, `requests: State` | `model` Path, `init` Path (`auto`), `trained` Path, `iterations` Int (5) |
//! | `pose-cca-fused`, `upper-face-cca-fused`, `mouth-cca-fused` | `state: State`, `frames: Frame`, `reference: RefUpdate` (optional) | `state: State` | as the unfused kinds |
//! | `reference-update` | `state: State`, `frames: Frame`, `observations: Observation` (optional) | `state: State`, `final: FinalState`, `reference: RefUpdate`, `checks: Check` | `model` Path, `alpha` Float (0.99), `reacquire` Bool (true) |
//! | `landmarks` | `frames: Frame`, `checks: Check` | `observations: Observation` | `model`, `landmarks` Path, `every` Int (5), `delay` Int (3), `on_residual`, `gain` (0.5), `dead_band` (0.03), `reset_above` (0.08), `lost_above` (0.25), `max_fit_nme` (0.12), `offset_gain` (1.0) Float, `learn_shape` Bool (true), `nice` Int (10) |
//! | `sink` | `final: FinalState`, `frames: Frame` (optional, for the overlay) | `final: FinalState` | `out` Path (required), `jsonl` Bool (false), `overlay` Bool (false) |

use super::*;

const INT_POS: ParamType = ParamType::Int {
    min: Some(1),
    max: None,
};

const MODEL: ParamSpec = param(
    "model",
    ParamType::Path,
    ParamDefault::Optional,
    "Candide-3 model file; when absent: $FACETRACK_MODEL, models/candide3.wfm, \
     ../shared/models/candide3.wfm",
);

const CCA_PARAMS: &[ParamSpec] = &[
    MODEL,
    param(
        "init",
        ParamType::Path,
        ParamDefault::Str("auto"),
        "the state of frame 0: `auto` (face and eye detection), an init file (RON) or 68 \
         landmarks of frame 0 (.pts / .csv); the same for every CCA stage",
    ),
    param(
        "trained",
        ParamType::Path,
        ParamDefault::Optional,
        "a trained model (the SFI's map G) to load instead of training on frame 0",
    ),
    param(
        "iterations",
        ParamType::Int {
            min: Some(1),
            max: Some(100),
        },
        ParamDefault::Int(5),
        "correction iterations per frame",
    ),
];

const STATE_IN: PortSpec = input(
    "state",
    MessageType::State,
    "the state to correct: the previous SFI's result, or the seed for this frame",
);
const STATE_OUT: PortSpec = output(
    "state",
    MessageType::State,
    "the corrected state after the last iteration",
);
const REFERENCE_IN: PortSpec = PortSpec {
    required: false,
    ..input(
        "reference",
        MessageType::RefUpdate,
        "updated reference patches; without it the frame-0 reference is kept",
    )
};

const CCA_PORTS: &[PortSpec] = &[
    STATE_IN,
    input(
        "patches",
        MessageType::Patch,
        "patches warped by patch-warp at the states this stage requested",
    ),
    REFERENCE_IN,
    STATE_OUT,
    output(
        "requests",
        MessageType::State,
        "the state of each iteration, at which patch-warp is asked for a patch",
    ),
];

const FUSED_PORTS: &[PortSpec] = &[
    STATE_IN,
    input(
        "frames",
        MessageType::Frame,
        "the shared frame, from which the stage warps its own SFI",
    ),
    REFERENCE_IN,
    STATE_OUT,
];

const fn cca(name: &'static str, doc: &'static str, ports: &'static [PortSpec]) -> KindSpec {
    KindSpec {
        name,
        doc,
        ports,
        params: CCA_PARAMS,
    }
}

/// The capture's default `max_in_flight`: frames published but not yet back on `done`.
/// With 2 the next frame is decoded and delivered while the sink writes the last, so the
/// sink's work is off the chain's critical path (throughput 1.1–1.35x that of 1, measured
/// in docs/speed.md, "Frames in flight"); each frame then waits about one frame period longer
/// before the chain takes it (capture-to-final latency up). The tracked states are the same
/// whatever the value: the chain takes one frame at a time.
pub const MAX_IN_FLIGHT: i64 = 2;

/// Every built-in kind. The one place ports and parameters are declared.
pub static KINDS: &[KindSpec] = &[
    KindSpec {
        name: "capture",
        doc: "reads a video file or camera and publishes its frames",
        ports: &[
            PortSpec {
                required: false,
                ..input(
                    "done",
                    MessageType::FinalState,
                    "final states coming back (link sink.final here): the capture keeps \
                     at most `max_in_flight` frames ahead of them",
                )
            },
            output(
                "frames",
                MessageType::Frame,
                "every decoded frame, in order",
            ),
            output(
                "end",
                MessageType::End,
                "once, after the last frame: how many frames the run has (link it to \
                 reference-update.end when a report lag holds final states back)",
            ),
        ],
        params: &[
            param(
                "input",
                ParamType::Path,
                ParamDefault::Required,
                "video file, or /dev/videoN for a camera",
            ),
            param(
                "pacing",
                ParamType::Enum(&["as-fast-as-possible", "realtime"]),
                ParamDefault::Str("as-fast-as-possible"),
                "as-fast-as-possible: the next frame when the pipeline has room; realtime: \
                 at the file's frame rate, dropping frames the pipeline cannot take",
            ),
            param(
                "width",
                INT_POS,
                ParamDefault::Optional,
                "camera capture width (also sizes the Frame buffers)",
            ),
            param(
                "height",
                INT_POS,
                ParamDefault::Optional,
                "camera capture height (also sizes the Frame buffers)",
            ),
            param(
                "fps",
                ParamType::Float {
                    min: Some(0.1),
                    max: Some(1000.0),
                },
                ParamDefault::Optional,
                "camera frame rate",
            ),
            param(
                "max_frames",
                INT_POS,
                ParamDefault::Optional,
                "stop after this many frames",
            ),
            param(
                "preload",
                ParamType::Bool,
                ParamDefault::Bool(false),
                "decode every frame before the run starts (benchmarks: decode excluded)",
            ),
            param(
                "max_in_flight",
                ParamType::Int {
                    min: Some(1),
                    max: Some(64),
                },
                ParamDefault::Int(MAX_IN_FLIGHT),
                "frames published but not yet back on `done` (the next frame is decoded \
                 meanwhile), besides those a landmarks stage's report_lag holds; 2: the \
                 sink writes one frame while the chain tracks the next (more throughput, \
                 more latency), 1: lowest latency; realtime pacing drops a frame rather \
                 than exceed it",
            ),
        ],
    },
    KindSpec {
        name: "patch-warp",
        doc: "warps the shape-free image patches the CCA stages request from the current frame",
        ports: &[
            input("frames", MessageType::Frame, "the frames to warp from"),
            PortSpec {
                many: true,
                ..input(
                    "requests",
                    MessageType::State,
                    "states to warp at, from every CCA stage (fan-in)",
                )
            },
            PortSpec {
                answers: Some("requests"),
                ..output(
                    "patches",
                    MessageType::Patch,
                    "one patch per request, tagged with its SFI, seq and iteration, to the \
                     stage that asked",
                )
            },
        ],
        params: &[MODEL],
    },
    cca(
        "pose-cca",
        "corrects the 6 pose parameters from the pose SFI (patches from patch-warp)",
        CCA_PORTS,
    ),
    cca(
        "upper-face-cca",
        "corrects the brow and eye parameters from the upper-face SFI (patches from patch-warp)",
        CCA_PORTS,
    ),
    cca(
        "mouth-cca",
        "corrects the lip and jaw parameters from the mouth SFI (patches from patch-warp)",
        CCA_PORTS,
    ),
    cca(
        "pose-cca-fused",
        "pose-cca that warps its own SFI from the shared frame",
        FUSED_PORTS,
    ),
    cca(
        "upper-face-cca-fused",
        "upper-face-cca that warps its own SFI from the shared frame",
        FUSED_PORTS,
    ),
    cca(
        "mouth-cca-fused",
        "mouth-cca that warps its own SFI from the shared frame",
        FUSED_PORTS,
    ),
    KindSpec {
        name: "reference-update",
        doc: "updates every reference patch x_ref <- a*x_ref + (1-a)*W(b_t, Y_t) and \
              closes the frame; judges it (loss of track, shot cuts) and, with no face \
              followed, searches the frame and trains a new tracker on a face it finds",
        ports: &[
            input("state", MessageType::State, "the state after the last SFI"),
            input(
                "frames",
                MessageType::Frame,
                "the frame to warp the new references from",
            ),
            output(
                "state",
                MessageType::State,
                "the seed state for the next frame",
            ),
            output("final", MessageType::FinalState, "the frame's final state"),
            output(
                "reference",
                MessageType::RefUpdate,
                "the updated reference patches, for the CCA stages",
            ),
            PortSpec {
                required: false,
                ..input(
                    "observations",
                    MessageType::Observation,
                    "the landmark checks' answers (link landmarks.observations here): the \
                     drift correction, with the schedule of the `landmarks` stage",
                )
            },
            output(
                "checks",
                MessageType::Check,
                "the frames the drift correction checks, for the `landmarks` stage",
            ),
            PortSpec {
                required: false,
                ..input(
                    "end",
                    MessageType::End,
                    "the end of the stream (link capture.end here): with the landmarks \
                     stage's `report_lag`, the final states still held are sent once the \
                     last frame is closed",
                )
            },
        ],
        params: &[
            MODEL,
            param(
                "alpha",
                ParamType::Float {
                    min: Some(0.0),
                    max: Some(1.0),
                },
                ParamDefault::Float(0.99),
                "reference forgetting factor a (1: never update)",
            ),
            param(
                "reacquire",
                ParamType::Bool,
                ParamDefault::Bool(true),
                "after a loss or a shot cut (and from frame 0 when it has no face), search \
                 every frame for a face and track it (false: the first loss ends tracking)",
            ),
        ],
    },
    KindSpec {
        name: "landmarks",
        doc: "the drift correction's checks: dlib's 68 landmarks in the box of the tracked \
              state, fitted from it (off the chain: reference-update applies the answer of \
              frame n when frame n + delay starts)",
        ports: &[
            input(
                "frames",
                MessageType::Frame,
                "the frames (between processes left in shared memory until their check \
                 comes, then read in place)",
            ),
            input(
                "checks",
                MessageType::Check,
                "the frames to check, from reference-update",
            ),
            output(
                "observations",
                MessageType::Observation,
                "each check's answer, to reference-update",
            ),
        ],
        params: &[
            MODEL,
            param(
                "landmarks",
                ParamType::Path,
                ParamDefault::Optional,
                "dlib's 68-point model; when absent: $FACETRACK_LANDMARKS, \
                 /usr/share/dlib/shape_predictor_68_face_landmarks.dat (libdlib-data)",
            ),
            param(
                "every",
                ParamType::Int {
                    min: Some(0),
                    max: Some(100_000),
                },
                ParamDefault::Int(5),
                "check every this many tracked frames from the acquisition (0: only on \
                 the residual trigger)",
            ),
            param(
                "delay",
                ParamType::Int {
                    min: Some(2),
                    max: Some(1000),
                },
                ParamDefault::Int(3),
                "the check of frame n is applied when frame n + delay starts (the stage \
                 has delay - 1 frames to answer; reference-update waits for a late answer)",
            ),
            param(
                "on_residual",
                ParamType::Float {
                    min: Some(0.0),
                    max: None,
                },
                ParamDefault::Optional,
                "also check a tracked frame whose pose residual is above this",
            ),
            param(
                "gain",
                ParamType::Float {
                    min: Some(0.0),
                    max: Some(1.0),
                },
                ParamDefault::Float(0.5),
                "the part of the disagreement beyond the dead band a blend removes",
            ),
            param(
                "dead_band",
                ParamType::Float {
                    min: Some(0.0),
                    max: None,
                },
                ParamDefault::Float(0.03),
                "disagreement (over the eye distance) left alone",
            ),
            param(
                "reset_above",
                ParamType::Float {
                    min: Some(0.0),
                    max: None,
                },
                ParamDefault::Float(0.08),
                "disagreement above which the state and the references are reset",
            ),
            param(
                "lost_above",
                ParamType::Float {
                    min: Some(0.0),
                    max: None,
                },
                ParamDefault::Float(0.25),
                "disagreement above which the track is judged lost",
            ),
            param(
                "max_fit_nme",
                ParamType::Float {
                    min: Some(0.0),
                    max: None,
                },
                ParamDefault::Float(0.12),
                "the landmark fit's error above which its answer is not trusted",
            ),
            param(
                "offset_gain",
                ParamType::Float {
                    min: Some(0.0),
                    max: Some(1.0),
                },
                ParamDefault::Float(1.0),
                "how far each check moves the output offset toward the bias a blend measured (0: no offset)",
            ),
            param(
                "learn_shape",
                ParamType::Bool,
                ParamDefault::Bool(true),
                "whether each check also fits the person's shape units, the reported \
                 vertices using their running mean, unless the init file gave the shape \
                 (false: the acquisition's shape)",
            ),
            param(
                "report_lag",
                ParamType::Int {
                    min: Some(0),
                    max: Some(crate::track::correct::MAX_REPORT_LAG as i64),
                },
                ParamDefault::Int(2),
                "reference-update sends each frame's final state this many frames late, with \
                 the checks applied by then (2 = delay - 1: every frame gets the checks of \
                 the frames up to its own; 0: as it is tracked); the capture's window \
                 grows by as many frames, and reference-update's `end` must be linked",
            ),
            param(
                "nice",
                ParamType::Int {
                    min: Some(0),
                    max: Some(19),
                },
                ParamDefault::Int(10),
                "how much lower the CPU priority of the stage's process (thread in one \
                 process) is than the chain's, as a nice increment: the chain's work comes \
                 first on shared cores; a check's answer is waited for at frame n + delay \
                 (0: the same priority)",
            ),
        ],
    },
    KindSpec {
        name: "sink",
        doc: "writes the final states (states.csv, optionally states.jsonl and the overlay \
              video) and republishes them",
        ports: &[
            input("final", MessageType::FinalState, "final states to write"),
            PortSpec {
                required: false,
                ..input(
                    "frames",
                    MessageType::Frame,
                    "the frames, for the overlay video (link capture.frames here)",
                )
            },
            output(
                "final",
                MessageType::FinalState,
                "the same states, for custom subscribers",
            ),
        ],
        params: &[
            param(
                "out",
                ParamType::Path,
                ParamDefault::Required,
                "output folder (created)",
            ),
            param(
                "jsonl",
                ParamType::Bool,
                ParamDefault::Bool(false),
                "also write states.jsonl",
            ),
            param(
                "overlay",
                ParamType::Bool,
                ParamDefault::Bool(false),
                "also write overlay.mp4: the mesh, frame number and status on every frame \
                 (needs `frames` linked)",
            ),
        ],
    },
];
