//! Tests of the graph module: shipped files, one test per mistake (message, line and
//! hint), overrides, limits, DOT, and no panic on any prefix.

use std::path::{Path, PathBuf};

use crate::graph::{
    apply_override, load, parse, parse_syntax, parse_with_overrides, to_dot, GraphError,
    MessageType, Problem, Restart, StageSource, Transport, ValidGraph, ValidStage, Value,
};

/// The paper's seven-stage graph: the schema's tests run on it (the default `pipeline.ron`
/// is it plus the landmarks stage, [`the_default_graph_is_the_paper_graph_and_the_landmarks_stage`]).
const DEFAULT: &str = include_str!("../../pipelines/paper.ron");
const IN_PROCESS: &str = include_str!("../../pipelines/in-process.ron");
const FUSED: &str = include_str!("../../pipelines/fused.ron");
const CUSTOM_SINK: &str = include_str!("../../pipelines/custom-sink.ron");
const MODULE_SOURCE: &str = include_str!("mod.rs");

/// custom-sink.ron with its udp-sink at a path relative to the graph's folder.
fn relative_sink() -> String {
    let bare = "exec: \"facetrack-udp-sink\"";
    assert!(CUSTOM_SINK.contains(bare), "custom-sink.ron names {bare}");
    CUSTOM_SINK.replacen(bare, "exec: \"../target/release/udp-sink\"", 1)
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// 1-based line of the first occurrence of `needle` (panics if absent: a test bug).
fn line_of(text: &str, needle: &str) -> usize {
    let at = text
        .find(needle)
        .unwrap_or_else(|| panic!("{needle:?} not in test text"));
    text[..at].matches('\n').count() + 1
}

/// 1-based line of the last occurrence of `needle`.
fn last_line_of(text: &str, needle: &str) -> usize {
    let at = text.rfind(needle).expect("needle in text");
    text[..at].matches('\n').count() + 1
}

/// `DEFAULT` with `from` replaced once by `to` (which must change the text).
fn edit(from: &str, to: &str) -> String {
    assert!(DEFAULT.contains(from), "{from:?} not in paper.ron");
    DEFAULT.replacen(from, to, 1)
}

fn parse_err(text: &str) -> GraphError {
    match parse(text, "test.ron") {
        Ok(_) => panic!("expected an error for:\n{text}"),
        Err(e) => e,
    }
}

/// Asserts the error is on `line`, its message contains `msg` and its hint `hint`.
fn check(e: &GraphError, line: usize, msg: &str, hint: &str) {
    let shown = e.to_string();
    assert_eq!(e.line(), Some(line), "wrong line in: {shown}");
    assert!(
        shown.starts_with(&format!("test.ron:{line}:")),
        "no file:line prefix: {shown}"
    );
    assert!(shown.contains(msg), "message lacks {msg:?}: {shown}");
    let h = e.hint().expect("a hint");
    assert!(h.contains(hint), "hint lacks {hint:?}: {h}");
    assert!(shown.contains("\n  hint: "), "hint not shown: {shown}");
}

/// A fresh temporary folder for one test.
fn temp_dir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("facetrack-graph-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

fn write_executable(path: &Path) {
    std::fs::create_dir_all(path.parent().expect("parent")).expect("mkdir");
    std::fs::write(path, "#!/bin/sh\nexit 0\n").expect("write");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    }
}

// ---------------------------------------------------------------- valid graphs

#[test]
fn default_graph_parses() {
    let g = parse(DEFAULT, "paper.ron").expect("valid");
    assert_eq!(g.graph.transport, Transport::Ipc);
    let names: Vec<&str> = g.stages.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "capture",
            "patch-warp",
            "pose-cca",
            "upper-face-cca",
            "mouth-cca",
            "reference-update",
            "sink"
        ]
    );
    assert_eq!(g.links.len(), 18);
    assert!(g.links.iter().all(|l| !l.from.stage.is_empty()));
    // Defaults are filled in, given values kept.
    let capture = g.stage("capture").expect("capture");
    assert_eq!(
        capture.params.get("input"),
        Some(&Value::String("samples/single_face.mp4".into()))
    );
    assert!(!capture.params.contains_key("width"));
    let pose = g.stage("pose-cca").expect("pose");
    assert_eq!(pose.params.get("iterations"), Some(&Value::Int(5)));
    let reference = g.stage("reference-update").expect("ref");
    assert_eq!(reference.params.get("alpha"), Some(&Value::Float(0.99)));
    assert!(matches!(pose.source, StageSource::Kind(k) if k.name == "pose-cca"));
    let link = g
        .links_from("patch-warp", "patches")
        .map(|l| l.to.stage.as_str())
        .collect::<Vec<_>>();
    assert_eq!(link, ["pose-cca", "upper-face-cca", "mouth-cca"]);
    assert_eq!(g.links_to("patch-warp", "requests").count(), 3);
}

#[test]
fn the_default_graph_is_the_paper_graph_and_the_landmarks_stage() {
    let default = load(&root().join("pipeline.ron")).expect("pipeline.ron");
    let paper = load(&root().join("pipelines/paper.ron")).expect("paper.ron");
    let names = |g: &ValidGraph| g.stages.iter().map(|s| s.name.clone()).collect::<Vec<_>>();
    let mut want = names(&paper);
    want.insert(6, "landmarks".into());
    assert_eq!(names(&default), want);
    let landmarks = default.stage("landmarks").expect("the landmarks stage");
    assert_eq!(landmarks.params.get("every"), Some(&Value::Int(5)));
    assert_eq!(landmarks.params.get("delay"), Some(&Value::Int(3)));
    assert_eq!(landmarks.params.get("report_lag"), Some(&Value::Int(2)));
    // Every link of the paper graph, and the correction's four.
    for l in &paper.links {
        assert!(default.links.contains(l), "{l:?}");
    }
    assert_eq!(default.links.len(), paper.links.len() + 4);
    assert_eq!(default.links_to("reference-update", "end").count(), 1);
    assert_eq!(default.links_to("landmarks", "frames").count(), 1);
    assert_eq!(default.links_to("landmarks", "checks").count(), 1);
    assert_eq!(
        default.links_to("reference-update", "observations").count(),
        1
    );
    // The same correction as `facetrack track`'s defaults (the library's).
    let c = crate::track::correct::CorrectionConfig::default();
    assert_eq!((c.every, c.delay, c.report_lag), (5, 3, 2));
}

/// The landmarks stage takes a frame only when its check comes (src/pipeline/landmarks.rs):
/// the frames wait in the frame service's queue, which holds the newest `delay +
/// max_in_flight + 1` (a delay over 8 counting as 8), however few stages are downstream.
#[test]
fn the_frames_of_a_landmarks_stage_wait_in_a_queue_as_long_as_a_check_can_take() {
    let text = std::fs::read_to_string(root().join("pipeline.ron")).unwrap();
    let queue = |sets: &[&str]| {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        let g = parse_with_overrides(&text, "pipeline.ron", &sets).expect("valid");
        g.limits
            .service("capture", "frames")
            .expect("frames")
            .buffer
    };
    // delay 3 + 4 in flight (max_in_flight 2 + report_lag 2) + 1: one more than the
    // seven stages downstream of the capture.
    assert_eq!(queue(&[]), 8);
    assert_eq!(queue(&["landmarks.delay=6"]), 11);
    // A longer delay counts as 8 (the queue is in shared memory).
    assert_eq!(queue(&["landmarks.delay=1000"]), 13);
    assert_eq!(
        queue(&[
            "landmarks.delay=2",
            "capture.max_in_flight=6",
            "landmarks.report_lag=1"
        ]),
        10
    );
    // Without a landmarks stage, the stages downstream (six).
    let paper = parse(DEFAULT, "paper.ron").expect("valid");
    assert_eq!(paper.limits.service("capture", "frames").unwrap().buffer, 6);
}

/// The capture's window counts the frames a report lag holds besides its own
/// `max_in_flight`, so that the capture stays a frame ahead of the chain with a lag.
#[test]
fn the_captures_window_counts_the_report_lags_frames_besides_its_own() {
    use crate::graph::validate::max_in_flight;
    let text = std::fs::read_to_string(root().join("pipeline.ron")).unwrap();
    let window = |sets: &[&str]| {
        let g = parse_with_overrides(&text, "pipeline.ron", sets).expect("valid");
        max_in_flight(&g.stages)
    };
    assert_eq!(window(&[]), 4);
    assert_eq!(window(&["landmarks.report_lag=0"]), 2);
    assert_eq!(window(&["capture.max_in_flight=1"]), 3);
    assert_eq!(
        window(&["capture.max_in_flight=1", "landmarks.report_lag=0"]),
        1
    );
    let paper = parse(DEFAULT, "paper.ron").expect("valid");
    assert_eq!(max_in_flight(&paper.stages), 2);
}

/// A landmarks stage that holds the final states back (`report_lag`, by default 2) needs
/// the end of the stream linked into reference-update; with `report_lag: 0` it does not.
#[test]
fn a_report_lag_without_the_end_of_the_stream_is_refused_at_the_reference_update() {
    let text = std::fs::read_to_string(root().join("pipeline.ron")).unwrap();
    let link = "        (\"capture.end\", \"reference-update.end\"),\n";
    assert!(text.contains(link));
    let cut = text.replacen(link, "", 1);
    let e = parse(&cut, "pipeline.ron").expect_err("no end link");
    let msg = e.to_string();
    // The line of the stage's name.
    let line = 1 + cut
        .lines()
        .position(|l| l.contains("name: \"reference-update\""))
        .unwrap();
    assert_eq!(e.line(), Some(line), "{msg}");
    assert!(
        msg.starts_with(&format!("pipeline.ron:{line}:")) && msg.contains("reference-update.end"),
        "{msg}"
    );
    assert!(
        msg.contains("(\"capture.end\", \"reference-update.end\")") && msg.contains("report_lag"),
        "{msg}"
    );
    let lag0 = cut.replacen("\"report_lag\": 2", "\"report_lag\": 0", 1);
    assert_ne!(lag0, cut);
    parse(&lag0, "pipeline.ron").expect("no lag, no end needed");
}

#[test]
fn shipped_graphs_validate() {
    let default = load(&root().join("pipelines/paper.ron")).expect("paper.ron");
    assert_eq!(default.graph.transport, Transport::Ipc);
    let in_process = load(&root().join("pipelines/in-process.ron")).expect("in-process.ron");
    assert_eq!(in_process.graph.transport, Transport::InProcess);
    // The same stages; only the processes of the default graph restart (threads cannot).
    let without_restart = |g: &ValidGraph| {
        g.stages
            .iter()
            .map(|s| ValidStage {
                restart: Restart::default(),
                ..s.clone()
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(without_restart(&in_process), without_restart(&default));
    assert!(default.stages.iter().all(|s| s.restart.restarts()));
    assert_eq!(in_process.links, default.links);
    let fused = load(&root().join("pipelines/fused.ron")).expect("fused.ron");
    assert!(fused.stage("patch-warp").is_none());
    assert_eq!(fused.stages.len(), 6);
    assert_eq!(
        fused
            .limits
            .service("capture", "frames")
            .expect("svc")
            .subscribers,
        5,
        "three CCA stages, reference-update and the sink"
    );
    // The in-memory copies are the shipped files.
    assert_eq!(
        IN_PROCESS,
        std::fs::read_to_string(root().join("pipelines/in-process.ron")).expect("read")
    );
    assert!(parse(FUSED, "pipelines/fused.ron").is_ok());
}

#[test]
fn custom_sink_validates_next_to_its_executable() {
    // Lay out a repository: pipelines/custom-sink.ron and target/release/udp-sink.
    let repo = temp_dir("custom-sink");
    let file = repo.join("pipelines/custom-sink.ron");
    std::fs::create_dir_all(file.parent().expect("parent")).expect("mkdir");
    std::fs::write(&file, relative_sink()).expect("write");
    write_executable(&repo.join("target/release/udp-sink"));
    let g = load(&file).expect("custom-sink.ron");
    let udp = g.stage("udp-sink").expect("udp-sink");
    match &udp.source {
        StageSource::Exec(p) => assert!(p.ends_with("target/release/udp-sink")),
        other => panic!("not exec: {other:?}"),
    }
    assert_eq!(
        udp.params.get("address"),
        Some(&Value::String("127.0.0.1:9000".into()))
    );
    // sink.final: the udp-sink and capture.done links plus two external subscribers.
    assert_eq!(
        g.limits.service("sink", "final").expect("svc").subscribers,
        4
    );
    let _ = std::fs::remove_dir_all(&repo);
}

#[test]
fn module_doc_example_validates() {
    let begin = MODULE_SOURCE.find("// GRAPH-EXAMPLE-BEGIN").expect("begin");
    let end = MODULE_SOURCE.find("// GRAPH-EXAMPLE-END").expect("end");
    let example: String = MODULE_SOURCE[begin..end]
        .lines()
        .skip(1)
        .map(|l| {
            l.strip_prefix("//! ")
                .unwrap_or(l.trim_start_matches("//!"))
        })
        .collect::<Vec<_>>()
        .join("\n");
    let dir = temp_dir("doc-example");
    write_executable(&dir.join("tools/udp-sink"));
    let file = dir.join("example.ron");
    std::fs::write(&file, &example).expect("write");
    let g = load(&file).unwrap_or_else(|e| panic!("{e}\n{example}"));
    assert_eq!(g.stages.len(), 8);
    assert!(g.graph.profiling.enabled);
    // udp.final and capture.done, plus external_subscribers: 2 on FinalState outputs.
    assert_eq!(
        g.limits.service("sink", "final").expect("svc").subscribers,
        4
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn comments_do_not_mislead_the_locator() {
    let text = edit(
        "    stages: [\n",
        "    stages: [\n        // (name: \"sink\", kind: \"old\"),\n",
    )
    .replacen("kind: \"sink\"", "kind: \"sinker\"", 1);
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "kind: \"sinker\""),
        "unknown stage kind \"sinker\"",
        "valid kinds",
    );
}

// ---------------------------------------------------------------- one test per mistake

#[test]
fn syntax_error_has_rons_position() {
    // A missing comma between two fields of patch-warp.
    let text = edit("kind: \"patch-warp\",", "kind: \"patch-warp\"");
    let e = parse_err(&text);
    assert!(matches!(e.problem(), Some(Problem::Syntax { .. })), "{e}");
    let line = e.line().expect("line");
    let kind_line = line_of(&text, "kind: \"patch-warp\"");
    assert!(line == kind_line || line == kind_line + 1, "{e}");
    assert!(e.to_string().contains("syntax error"));
    assert!(e
        .hint()
        .expect("hint")
        .contains("example in the graph module"));
}

#[test]
fn unknown_field_is_a_syntax_error_listing_fields() {
    let text = edit(
        "kind: \"mouth-cca\",",
        "kind: \"mouth-cca\",\n            colour: 3,",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "colour"),
        "colour",
        "stage fields: name, kind, exec",
    );
}

#[test]
fn unknown_stage_kind_lists_kinds() {
    let text = edit("kind: \"capture\"", "kind: \"capturer\"");
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "\"capturer\""),
        "unknown stage kind \"capturer\" in stage \"capture\"",
        "valid kinds: capture, patch-warp, pose-cca",
    );
    assert!(matches!(e.problem(), Some(Problem::UnknownKind { .. })));
}

#[test]
fn unknown_port_lists_the_stages_ports() {
    let text = edit(
        "(\"capture.frames\", \"patch-warp.frames\")",
        "(\"capture.frame\", \"patch-warp.frames\")",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "\"capture.frame\""),
        "unknown output port \"frame\" on stage \"capture\"",
        "Output ports of \"capture\" (capture): frames (Frame)",
    );
}

#[test]
fn link_from_an_input_says_so() {
    let text = edit(
        "(\"capture.frames\", \"patch-warp.frames\")",
        "(\"patch-warp.frames\", \"capture.frames\")",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "(\"patch-warp.frames\""),
        "unknown output port \"frames\" on stage \"patch-warp\"",
        "is an input port; a link goes from an output to an input",
    );
}

#[test]
fn message_type_mismatch() {
    let text = edit(
        "(\"reference-update.state\", \"pose-cca.state\")",
        "(\"capture.frames\", \"pose-cca.state\")",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "(\"capture.frames\", \"pose-cca.state\")"),
        "message type mismatch: \"capture.frames\" sends Frame but \"pose-cca.state\" takes State",
        "feed \"pose-cca.state\" from an output sending State",
    );
}

#[test]
fn unconnected_required_input_names_candidates() {
    let text = edit(
        "        (\"mouth-cca.state\", \"reference-update.state\"),\n",
        "",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "name: \"reference-update\""),
        "required input \"reference-update.state\" is not connected",
        "\"mouth-cca.state\"",
    );
}

#[test]
fn duplicate_stage_name_points_at_the_second() {
    let text = edit("name: \"upper-face-cca\"", "name: \"pose-cca\"");
    let e = parse_err(&text);
    check(
        &e,
        last_line_of(&text, "name: \"pose-cca\""),
        "duplicate stage name \"pose-cca\"",
        "stage names must be unique",
    );
}

#[test]
fn parameter_of_the_wrong_type() {
    let text = edit("\"iterations\": 5", "\"iterations\": \"five\"");
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "\"five\""),
        "parameter \"iterations\" of stage \"pose-cca\" must be an integer in 1..=100, found the string \"five\"",
        "correction iterations per frame",
    );
}

#[test]
fn parameter_out_of_range() {
    let text = edit("\"alpha\": 0.99", "\"alpha\": 1.5");
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "\"alpha\": 1.5"),
        "must be a number in 0..=1, found the number 1.5",
        "forgetting factor",
    );
}

#[test]
fn enum_parameter_lists_values() {
    let text = edit("\"as-fast-as-possible\"", "\"slow\"");
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "\"slow\""),
        "must be one of \"as-fast-as-possible\", \"realtime\", found the string \"slow\"",
        "\"pacing\" takes one of",
    );
}

#[test]
fn unknown_parameter_lists_parameters() {
    let text = edit("\"jsonl\": false", "\"json\": false");
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "\"json\""),
        "unknown parameter \"json\" for stage \"sink\" (kind sink)",
        "kind sink takes the parameters: out, jsonl",
    );
}

#[test]
fn missing_required_parameter() {
    let text = edit(
        "                \"input\": \"samples/single_face.mp4\",\n",
        "",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "params: {\n                \"pacing\""),
        "missing required parameter \"input\" for stage \"capture\" (kind capture)",
        "add \"input\": <a path string>",
    );
}

#[test]
fn bare_exec_names_are_looked_up_next_to_the_program_then_in_path() {
    let dir = crate::graph::stage_dir();
    let name = format!("facetrack-test-exec-{}", std::process::id());
    let here = dir.join(&name);
    write_executable(&here);
    let base = Path::new("/nonexistent");
    assert_eq!(crate::graph::resolve_exec(Path::new(&name), base), here);
    let _ = std::fs::remove_file(&here);
    // In PATH: `sh` exists on every machine this runs on.
    let sh = crate::graph::resolve_exec(Path::new("sh"), base);
    assert!(
        sh.is_absolute() && sh.ends_with("sh") && sh.is_file(),
        "{}",
        sh.display()
    );
    // Missing: reported where a built stage would be.
    assert_eq!(
        crate::graph::resolve_exec(Path::new("no-such-stage-xyz"), base),
        dir.join("no-such-stage-xyz")
    );
    // Paths with a folder stay relative to the graph.
    assert_eq!(
        crate::graph::resolve_exec(Path::new("bin/x"), base),
        base.join("bin/x")
    );
}

#[test]
fn exec_that_does_not_exist() {
    let dir = temp_dir("exec-missing");
    let text = relative_sink();
    let e = parse_err_at(&text, &dir.join("pipelines/custom-sink.ron"));
    let shown = e.to_string();
    assert_eq!(
        e.line(),
        Some(line_of(&text, "exec: \"../target")),
        "{shown}"
    );
    assert!(
        shown.contains("executable of stage \"udp-sink\" not found"),
        "{shown}"
    );
    assert!(shown.contains("target/release/udp-sink"), "{shown}");
    assert!(e
        .hint()
        .expect("hint")
        .contains("relative to the graph file's folder"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn exec_that_is_not_executable() {
    let dir = temp_dir("exec-mode");
    let file = dir.join("pipelines/custom-sink.ron");
    let bin = dir.join("target/release/udp-sink");
    std::fs::create_dir_all(bin.parent().expect("parent")).expect("mkdir");
    std::fs::write(&bin, "not a program").expect("write");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&bin, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        let text = relative_sink();
        let e = parse_err_at(&text, &file);
        assert_eq!(e.line(), Some(line_of(&text, "exec: \"../target")), "{e}");
        assert!(e.to_string().contains("is not an executable file"), "{e}");
        assert!(e.hint().expect("hint").contains("chmod +x"));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn parse_err_at(text: &str, file: &Path) -> GraphError {
    std::fs::create_dir_all(file.parent().expect("parent")).expect("mkdir");
    std::fs::write(file, text).expect("write");
    load(file).expect_err("expected an error")
}

/// Two programs feeding each other and nothing else: a cycle with no source.
const CYCLE: &str = r#"(
    transport: Ipc,
    stages: [
        (name: "capture", kind: "capture", params: { "input": "in.mp4" }),
        (
            name: "a",
            exec: "/bin/sh",
            ports: [(name: "x", direction: In, message: State), (name: "y", direction: Out, message: State)],
        ),
        (
            name: "b",
            exec: "/bin/sh",
            ports: [(name: "x", direction: In, message: State), (name: "y", direction: Out, message: State)],
        ),
    ],
    links: [("a.y", "b.x"), ("b.y", "a.x")],
)"#;

#[test]
#[cfg(unix)]
fn cycle_with_no_source() {
    let e = parse_err(CYCLE);
    check(
        &e,
        line_of(CYCLE, "name: \"a\""),
        "stage \"a\" is in a cycle that no source feeds: a -> b -> a",
        "add a link from \"capture\"",
    );
    // Fed from a source, the same cycle is fine.
    let fed = CYCLE
        .replace(
            "(name: \"x\", direction: In, message: State), (name: \"y\", direction: Out, message: State)],\n        ),\n        (\n            name: \"b\"",
            "(name: \"x\", direction: In, message: State, many: true), (name: \"y\", direction: Out, message: State)],\n        ),\n        (\n            name: \"b\"",
        )
        .replace(
            "(name: \"capture\", kind: \"capture\", params: { \"input\": \"in.mp4\" }),",
            "(name: \"capture\", kind: \"capture\", params: { \"input\": \"in.mp4\" }),\n        (name: \"s\", exec: \"/bin/sh\", ports: [(name: \"o\", direction: Out, message: State)]),",
        )
        .replace("(\"b.y\", \"a.x\")]", "(\"b.y\", \"a.x\"), (\"s.o\", \"a.x\")]");
    parse(&fed, "test.ron").unwrap_or_else(|e| panic!("{e}\n{fed}"));
}

#[test]
fn malformed_link_endpoint_is_named() {
    let text = edit(
        "(\"capture.frames\", \"reference-update.frames\")",
        "(\"capture.frames\", \"reference-update\")",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "\"reference-update\")"),
        "malformed link endpoint \"reference-update\"",
        "a link endpoint is \"stage.port\"",
    );
}

#[test]
fn link_to_an_unknown_stage() {
    let text = edit("\"sink.final\")", "\"sinc.final\")");
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "\"sinc.final\""),
        "unknown stage \"sinc\" in \"sinc.final\"",
        "stages: capture, patch-warp",
    );
}

#[test]
fn second_link_into_a_single_input() {
    let text = edit(
        "        (\"pose-cca.state\", \"upper-face-cca.state\"),\n",
        "        (\"pose-cca.state\", \"upper-face-cca.state\"),\n        (\"reference-update.state\", \"upper-face-cca.state\"),\n",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(
            &text,
            "(\"reference-update.state\", \"upper-face-cca.state\")",
        ),
        "input \"upper-face-cca.state\" is already fed by \"pose-cca.state\"",
        "remove one of the links",
    );
}

#[test]
fn duplicate_link() {
    let text = edit(
        "        (\"patch-warp.patches\", \"pose-cca.patches\"),\n",
        "        (\"patch-warp.patches\", \"pose-cca.patches\"),\n        (\"patch-warp.patches\", \"pose-cca.patches\"),\n",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "(\"patch-warp.patches\", \"pose-cca.patches\")") + 1,
        "duplicate link \"patch-warp.patches\" -> \"pose-cca.patches\"",
        "remove one",
    );
}

#[test]
fn kind_and_exec_together() {
    let text = edit(
        "kind: \"sink\",",
        "kind: \"sink\",\n            exec: \"/bin/sh\",",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "name: \"sink\""),
        "stage \"sink\" must have exactly one of `kind` and `exec`",
        "write `kind: \"...\"`",
    );
}

#[test]
fn exec_without_ports() {
    let text = edit("kind: \"sink\",", "exec: \"/bin/sh\",");
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "exec: \"/bin/sh\""),
        "exec stage \"sink\" declares no ports",
        "ports: [(name: \"final\"",
    );
}

#[test]
fn ports_on_a_builtin_kind() {
    let text = edit(
        "kind: \"sink\",",
        "kind: \"sink\",\n            ports: [(name: \"final\", direction: In, message: FinalState)],",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "ports: [(name"),
        "stage \"sink\" declares ports, but its kind fixes them",
        "kind sink has the ports input final (FinalState), input frames (Frame), output final (FinalState)",
    );
}

#[test]
fn invalid_stage_name() {
    let text = edit("name: \"sink\"", "name: \"my.sink\"");
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "\"my.sink\""),
        "invalid stage name \"my.sink\"",
        "without dots",
    );
}

#[test]
fn profiling_precision_out_of_range() {
    let text = edit("histogram_precision: 3", "histogram_precision: 9");
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "histogram_precision: 9"),
        "histogram_precision must be in 1..=5, found 9",
        "significant decimal digits",
    );
}

#[test]
fn waiting_spin_defaults_and_range() {
    let ok = |text: &str| parse(text, "test.ron").expect("valid graph");
    let g = ok(&edit(
        "    profiling:",
        "    waiting: (spin_us: 250),\n    profiling:",
    ));
    assert_eq!(g.graph.waiting.spin_us, 250);
    assert_eq!(
        ok(DEFAULT).graph.waiting.spin(),
        std::time::Duration::from_micros(crate::graph::Waiting::DEFAULT_SPIN_US as u64)
    );
    let text = edit(
        "    profiling:",
        "    waiting: (spin_us: 20000),\n    profiling:",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "spin_us: 20000"),
        "spin_us must be in 0..=10000, found 20000",
        "polls before it parks",
    );
}

#[test]
fn limit_override_below_what_the_graph_needs() {
    let text = edit(
        "    profiling:",
        "    limits: (\n        buffer_size: 4,\n        max_subscribers: 2,\n    ),\n    profiling:",
    );
    let e = parse_err(&text);
    check(
        &e,
        line_of(&text, "max_subscribers: 2"),
        "limit `max_subscribers` = 2 is too small: the graph needs at least 6",
        "raise it to at least 6",
    );
}

// ---------------------------------------------------------------- overrides

#[test]
fn overrides_set_typed_values() {
    let mut graph = parse_syntax(DEFAULT, "paper.ron").expect("syntax");
    apply_override(&mut graph, "capture.input=other.mp4").expect("input");
    apply_override(&mut graph, "capture.pacing=\"realtime\"").expect("pacing");
    apply_override(&mut graph, "capture.width=640").expect("width");
    apply_override(&mut graph, "pose-cca.iterations=7").expect("iterations");
    apply_override(&mut graph, "reference-update.alpha=1").expect("alpha");
    apply_override(&mut graph, "sink.jsonl=true").expect("jsonl");
    let capture = &graph.stages[0].params;
    assert_eq!(
        capture.get("input"),
        Some(&Value::String("other.mp4".into()))
    );
    assert_eq!(
        capture.get("pacing"),
        Some(&Value::String("realtime".into()))
    );
    assert_eq!(capture.get("width"), Some(&Value::Int(640)));
    assert_eq!(
        graph.stages[2].params.get("iterations"),
        Some(&Value::Int(7))
    );
    assert_eq!(
        graph.stages[5].params.get("alpha"),
        Some(&Value::Float(1.0))
    );
    assert_eq!(
        graph.stages[6].params.get("jsonl"),
        Some(&Value::Bool(true))
    );
}

#[test]
fn override_supplies_a_missing_required_parameter() {
    let text = edit(
        "                \"input\": \"samples/single_face.mp4\",\n",
        "",
    );
    assert!(parse(&text, "test.ron").is_err());
    let g = parse_with_overrides(&text, "test.ron", &["capture.input=cam.mp4"]).expect("valid");
    assert_eq!(
        g.stage("capture").expect("capture").params.get("input"),
        Some(&Value::String("cam.mp4".into()))
    );
}

fn override_err(spec: &str) -> GraphError {
    let mut graph = parse_syntax(DEFAULT, "paper.ron").expect("syntax");
    let e = apply_override(&mut graph, spec).expect_err("expected an override error");
    assert!(e.to_string().starts_with(&format!("--set {spec}: ")), "{e}");
    e
}

#[test]
fn override_of_an_unknown_stage() {
    let e = override_err("captur.input=x.mp4");
    assert!(e.to_string().contains("unknown stage \"captur\""), "{e}");
    assert!(e
        .hint()
        .expect("hint")
        .contains("stages: capture, patch-warp"));
}

#[test]
fn override_of_an_unknown_parameter() {
    let e = override_err("pose-cca.iters=3");
    assert!(
        e.to_string()
            .contains("unknown parameter \"iters\" for stage \"pose-cca\""),
        "{e}"
    );
    assert!(e
        .hint()
        .expect("hint")
        .contains("model, init, trained, iterations"));
}

#[test]
fn override_of_the_wrong_type() {
    let e = override_err("pose-cca.iterations=many");
    assert!(
        e.to_string()
            .contains("must be an integer in 1..=100, found \"many\""),
        "{e}"
    );
    let e = override_err("capture.pacing=slow");
    assert!(
        e.to_string()
            .contains("must be one of \"as-fast-as-possible\""),
        "{e}"
    );
    let e = override_err("sink.jsonl=yes");
    assert!(e.to_string().contains("must be a bool"), "{e}");
}

#[test]
fn malformed_override() {
    for spec in ["capture.input", "capture=x", ".input=x", "capture.=x", ""] {
        let e = override_err(spec);
        assert_eq!(e.problem(), Some(&Problem::MalformedOverride), "{spec}");
        assert!(e.hint().expect("hint").contains("stage.param=value"));
    }
}

#[test]
fn override_on_an_exec_stage_infers_the_type() {
    let mut graph = parse_syntax(CUSTOM_SINK, "custom-sink.ron").expect("syntax");
    apply_override(&mut graph, "udp-sink.port=9001").expect("port");
    apply_override(&mut graph, "udp-sink.address=\"10.0.0.1:1\"").expect("address");
    apply_override(&mut graph, "udp-sink.rate=0.5").expect("rate");
    let p = &graph.stages[7].params;
    assert_eq!(p.get("port"), Some(&Value::Int(9001)));
    assert_eq!(p.get("address"), Some(&Value::String("10.0.0.1:1".into())));
    assert_eq!(p.get("rate"), Some(&Value::Float(0.5)));
}

// ---------------------------------------------------------------- limits and DOT

#[test]
fn limits_of_the_default_graph() {
    let g = parse(DEFAULT, "paper.ron").expect("valid");
    let l = &g.limits;
    let svc = |s: &str, p: &str| l.service(s, p).unwrap_or_else(|| panic!("{s}.{p}"));
    let frames = svc("capture", "frames");
    assert_eq!(frames.service, "facetrack/capture/frames");
    assert_eq!(frames.message, MessageType::Frame);
    // patch-warp, reference-update and the sink (overlay), plus the three unfused CCA
    // stages reading frame 0.
    assert_eq!(frames.subscribers, 6);
    assert_eq!(frames.publishers, 2, "the capture restarts on failure");
    assert_eq!(frames.loans, 2);
    assert_eq!(
        frames.buffer, 6,
        "every other stage is downstream of capture"
    );
    assert_eq!(frames.history, 0);
    assert_eq!(frames.max_slice_len, None, "no width/height given");
    let patches = svc("patch-warp", "patches");
    assert_eq!(patches.subscribers, 3);
    assert_eq!(patches.publishers, 2, "patch-warp restarts on failure");
    assert_eq!(patches.buffer, 3);
    assert_eq!(svc("pose-cca", "requests").subscribers, 1);
    assert_eq!(svc("reference-update", "reference").subscribers, 3);
    assert_eq!(svc("reference-update", "state").history, 1);
    // FinalState outputs: links + 2 external subscribers.
    assert_eq!(svc("reference-update", "final").subscribers, 3);
    assert_eq!(svc("sink", "final").subscribers, 3);
    assert_eq!(svc("reference-update", "reference").buffer, 3);
    assert_eq!(svc("sink", "final").buffer, 8);
    // Its stages restart: the final states are sent again in order, without a history.
    assert_eq!(svc("sink", "final").history, 0);
    assert_eq!(svc("reference-update", "final").history, 0);
    // Unconnected outputs still get a service.
    assert_eq!(svc("mouth-cca", "requests").subscribers, 1);
    // reference-update's `checks` (for a landmarks stage) is unlinked here.
    assert_eq!(svc("reference-update", "checks").subscribers, 0);
    // The capture's end of the stream, unlinked here, is kept for a late subscriber.
    assert_eq!(svc("capture", "end").history, 1);
    assert_eq!(l.services.len(), 14);
    assert_eq!(l.max_subscribers(), 6);
    assert_eq!(l.max_publishers(), 2);
    assert_eq!(l.max_nodes, 7 + 2 + 1);
}

#[test]
fn frame_slice_length_from_capture_size_and_overrides() {
    let g = parse_with_overrides(
        DEFAULT,
        "paper.ron",
        &["capture.width=640", "capture.height=480"],
    )
    .expect("valid");
    let frames = g.limits.service("capture", "frames").expect("svc");
    assert_eq!(frames.max_slice_len, Some(640 * 480 * 3));

    let text = edit(
        "    profiling:",
        "    limits: (max_frame_bytes: 1000, max_subscribers: 6, history_size: 2),\n    profiling:",
    );
    let g = parse(&text, "test.ron").expect("valid");
    let frames = g.limits.service("capture", "frames").expect("svc");
    assert_eq!(frames.max_slice_len, Some(1000));
    assert_eq!(frames.subscribers, 6);
    assert_eq!(frames.history, 2);
}

#[test]
fn dot_has_every_stage_and_edge() {
    for (file, text) in [("paper.ron", DEFAULT), ("fused.ron", FUSED)] {
        let g = parse(text, file).expect("valid");
        let dot = to_dot(&g);
        assert!(dot.starts_with("digraph facetrack {"), "{dot}");
        assert!(dot.trim_end().ends_with('}'));
        for s in &g.stages {
            let node = format!("\"{}\" [label=\"{}\\n{}\"", s.name, s.name, s.kind_name());
            assert!(dot.contains(&node), "{node} missing from\n{dot}");
        }
        for l in &g.links {
            let edge = format!(
                "\"{}\" -> \"{}\" [label=\"{}\", taillabel=\"{}\", headlabel=\"{}\"]",
                l.from.stage, l.to.stage, l.message, l.from.port, l.to.port
            );
            assert!(dot.contains(&edge), "{edge} missing from\n{dot}");
        }
        assert_eq!(dot.matches(" -> ").count(), g.links.len());
    }
}

// ---------------------------------------------------------------- robustness

#[test]
fn no_panic_on_any_prefix() {
    for text in [DEFAULT, CUSTOM_SINK, CYCLE] {
        for (i, _) in text.char_indices().chain([(text.len(), ' ')]) {
            let prefix = &text[..i];
            if let Err(e) = parse(prefix, "prefix.ron") {
                if let Some(line) = e.line() {
                    assert!(line >= 1, "line 0 for prefix {i}: {e}");
                }
                assert!(!e.to_string().is_empty());
            }
        }
    }
}

#[test]
fn no_panic_on_single_line_deletions() {
    let lines: Vec<&str> = DEFAULT.lines().collect();
    for skip in 0..lines.len() {
        let text: String = lines
            .iter()
            .enumerate()
            .filter(|&(i, _)| i != skip)
            .map(|(_, l)| format!("{l}\n"))
            .collect();
        if let Err(e) = parse(&text, "t.ron") {
            assert!(e.line().is_some_and(|l| l >= 1), "{e}");
        }
    }
}

#[test]
fn non_ascii_text_is_located_by_characters() {
    let text = edit("kind: \"capture\"", "kind: \"capturé\"");
    let text = text.replacen("(\n    transport", "// é\n(\n    transport", 1);
    let e = parse_err(&text);
    let loc = e.location().expect("location");
    assert_eq!(loc.line, line_of(&text, "capturé"));
    assert_eq!(loc.col, 13, "{e}");
}

#[test]
fn patches_go_on_a_service_per_requester_and_a_watcher_gets_the_shared_one() {
    let text = DEFAULT
        .replacen(
            "    ],\n    links: [\n",
            "        (\n            name: \"patch-watch\",\n            exec: \"/bin/cat\",\n            \
             ports: [(name: \"patches\", direction: In, message: Patch)],\n        ),\n    ],\n    links: [\n        \
             (\"patch-warp.patches\", \"patch-watch.patches\"),\n",
            1,
        );
    let g = parse(&text, "test.ron").expect("valid graph");
    for cca in ["pose-cca", "upper-face-cca", "mouth-cca"] {
        assert!(g.asks("patch-warp", "patches", cca));
        assert_eq!(
            g.service_port("patch-warp", "patches", cca),
            format!("patches.{cca}")
        );
    }
    // A stage that sends no request gets every patch, on the output's own service.
    assert!(!g.asks("patch-warp", "patches", "patch-watch"));
    assert_eq!(
        g.service_port("patch-warp", "patches", "patch-watch"),
        "patches"
    );
    // Outputs that answer nothing keep their name.
    assert_eq!(g.service_port("capture", "frames", "patch-warp"), "frames");
    assert_eq!(
        g.service_port("pose-cca", "state", "upper-face-cca"),
        "state"
    );
    assert!(!g.asks("pose-cca", "requests", "patch-warp"));
}
