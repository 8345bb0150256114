//! Property tests of every parser and of message validation: arbitrary input never
//! panics; what the writers write reads back; a valid file with one line mutated either
//! still parses or fails with an error pointing at a line inside the file.
//!
//! Case counts are modest (`PROPTEST_CASES` raises them) so the suite runs in seconds.

use std::path::{Path, PathBuf};

use proptest::prelude::*;

use facetrack::graph::{self, GraphError};
use facetrack::io::init::{Init, InitError};
use facetrack::io::pts::{parse_pts, PtsError, N_PTS};
use facetrack::io::states_csv::{self, CsvError, StateRow, Status};
use facetrack::model::wfm::{parse_wfm, WfmError};
use facetrack::model::{N_STATE, N_VERTICES};
use facetrack::pipeline::ipc::{validate_frame, FrameHeader, RunId, MAX_FRAME_SIDE};
use facetrack::pipeline::messages::{
    validate_patch, validate_ref_update, PatchHeader, PatchMsg, RefUpdateHeader, StateMsg,
    MAX_PATCH_LEN, MAX_SFI_VALUES,
};

fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases: std::env::var("PROPTEST_CASES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(cases),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// The real Candide-3 model text, if there is one (else a tiny model of the same format).
fn model_text() -> String {
    let candidates = [
        std::env::var_os("FACETRACK_MODEL").map(PathBuf::from),
        Some(root().join("models/candide3.wfm")),
        Some(root().join("../shared/models/candide3.wfm")),
    ];
    match candidates.into_iter().flatten().find(|p| p.is_file()) {
        Some(p) => String::from_utf8_lossy(&std::fs::read(p).unwrap()).into_owned(),
        None => {
            eprintln!("no Candide-3 model (FACETRACK_MODEL): mutating a tiny model instead");
            TINY_WFM.to_string()
        }
    }
}

const TINY_WFM: &str = "# tiny\n# VERTEX LIST:\n3\n0 0 0\n1 0 0\n0 1 0\n\n# FACE LIST:\n1\n0 1 2\n# ANIMATION UNITS LIST:\n1\n# AUV0 Test unit (AU1)\n1\n2 0 0.5 0\n# SHAPE UNITS LIST:\n1\n# Width\n2\n1 0.1 0 0\n0 -0.1 0 0\n# ANIMATION PARAMETERS:\n0\n# SHAPE PARAMETERS:\n1\n0 0.5\n# TEXTURE:\n0\n# GLOBAL MOTION:\n0 0 0\n1 1 1\n0 0 0\n";

/// One edit of a line-based text: what to do to which line.
#[derive(Debug, Clone)]
enum Mutation {
    /// Delete the line.
    Delete,
    /// Write it twice.
    Duplicate,
    /// Replace it with this text.
    Replace(String),
    /// Replace one whitespace-separated token with this text.
    Token(usize, String),
    /// Cut the file after this line, in the middle of it (at this char fraction).
    Cut(u8),
}

fn token() -> impl Strategy<Value = String> {
    prop_oneof![
        Just(String::new()),
        Just("nan".to_string()),
        Just("-1".to_string()),
        Just("1e400".to_string()),
        Just("99999999999999999999".to_string()),
        Just("#".to_string()),
        Just("{".to_string()),
        Just("}".to_string()),
        Just("(".to_string()),
        Just("\"".to_string()),
        (0i64..300).prop_map(|n| n.to_string()),
        "[ -~]{0,12}",
    ]
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        Just(Mutation::Delete),
        Just(Mutation::Duplicate),
        token().prop_map(Mutation::Replace),
        (0usize..6, token()).prop_map(|(i, t)| Mutation::Token(i, t)),
        any::<u8>().prop_map(Mutation::Cut),
    ]
}

/// Applies `m` to line `at` (modulo the line count) of `text`.
fn mutate(text: &str, at: usize, m: &Mutation) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    if lines.is_empty() {
        return String::new();
    }
    let at = at % lines.len();
    match m {
        Mutation::Delete => {
            lines.remove(at);
        }
        Mutation::Duplicate => {
            let l = lines[at].clone();
            lines.insert(at, l);
        }
        Mutation::Replace(s) => lines[at] = s.clone(),
        Mutation::Token(i, s) => {
            let mut toks: Vec<String> = lines[at].split_whitespace().map(str::to_string).collect();
            if !toks.is_empty() {
                let i = i % toks.len();
                toks[i] = s.clone();
                lines[at] = toks.join(" ");
            }
        }
        Mutation::Cut(f) => {
            let l = &lines[at];
            let chars: Vec<char> = l.chars().collect();
            let keep = chars.len() * (*f as usize) / 256;
            lines[at] = chars[..keep].iter().collect();
            lines.truncate(at + 1);
        }
    }
    lines.join("\n") + "\n"
}

fn n_lines(text: &str) -> usize {
    text.lines().count()
}

fn pts_text(points: &[[f64; 2]]) -> String {
    let mut s = format!("version: 1\nn_points: {}\n{{\n", points.len());
    for p in points {
        s += &format!("{} {}\n", p[0], p[1]);
    }
    s + "}\n"
}

fn finite() -> impl Strategy<Value = f64> {
    prop_oneof![-1e6f64..1e6, -1.0f64..1.0, Just(0.0)]
}

// ---------------------------------------------------------------------------------------
// .wfm
// ---------------------------------------------------------------------------------------

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn wfm_never_panics_on_arbitrary_text(text in "(\\PC|\n|#|[0-9 .-]){0,400}") {
        let _ = parse_wfm(&text, "x.wfm");
    }

    #[test]
    fn wfm_never_panics_on_arbitrary_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        let _ = parse_wfm(&String::from_utf8_lossy(&bytes), "x.wfm");
    }
}

proptest! {
    #![proptest_config(config(64))]

    #[test]
    fn a_mutated_model_parses_or_names_a_line_in_the_file(
        at in any::<usize>(),
        m in mutation(),
    ) {
        let text = mutate(&model_text(), at, &m);
        match parse_wfm(&text, "m.wfm") {
            Ok(_) => {}
            Err(WfmError::Syntax { file, line, message }) => {
                prop_assert_eq!(file, "m.wfm");
                prop_assert!(line >= 1 && line <= n_lines(&text), "line {} of {}: {}", line, n_lines(&text), message);
                prop_assert!(!message.is_empty());
            }
            Err(e) => prop_assert!(false, "unexpected {}", e),
        }
    }
}

// ---------------------------------------------------------------------------------------
// RON graphs
// ---------------------------------------------------------------------------------------

fn default_graph() -> String {
    std::fs::read_to_string(root().join("pipeline.ron")).unwrap()
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn graph_never_panics_on_arbitrary_text(text in "(\\PC|\n|[(){}\\[\\]:,\"]){0,300}") {
        let _ = graph::parse(&text, "x.ron");
    }

    #[test]
    fn overrides_never_panic(spec in "[ -~]{0,40}") {
        let mut g = graph::parse_syntax(&default_graph(), "pipeline.ron").unwrap();
        let _ = graph::apply_override(&mut g, &spec);
    }
}

proptest! {
    #![proptest_config(config(64))]

    #[test]
    fn a_mutated_graph_parses_or_names_a_line_in_the_file(at in any::<usize>(), m in mutation()) {
        let text = mutate(&default_graph(), at, &m);
        match graph::parse(&text, "g.ron") {
            Ok(_) => {}
            Err(GraphError::Invalid { location, hint, .. }) => {
                prop_assert_eq!(location.file.as_str(), "g.ron");
                let n = n_lines(&text);
                // ron reports an unexpected end of file on the line after the last one.
                prop_assert!(location.line >= 1 && location.line <= n + 1, "line {} of {}", location.line, n);
                prop_assert!(location.col >= 1);
                prop_assert!(!hint.is_empty());
            }
            Err(e) => prop_assert!(false, "unexpected {}", e),
        }
    }
}

#[test]
fn graphs_round_trip_through_the_ron_writer() {
    for f in [
        "pipeline.ron",
        "pipelines/fused.ron",
        "pipelines/in-process.ron",
    ] {
        let text = std::fs::read_to_string(root().join(f)).unwrap();
        let g = graph::parse_syntax(&text, f).unwrap();
        let opts = ron::Options::default()
            .with_default_extension(ron::extensions::Extensions::IMPLICIT_SOME);
        let written = opts
            .to_string_pretty(&g, ron::ser::PrettyConfig::default())
            .unwrap();
        let back = graph::parse_syntax(&written, f).unwrap_or_else(|e| panic!("{e}\n{written}"));
        assert_eq!(back, g, "{f}");
    }
}

// ---------------------------------------------------------------------------------------
// .pts
// ---------------------------------------------------------------------------------------

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn pts_never_panics(text in "(\\PC|\n|[{}:0-9 .]){0,300}") {
        let _ = parse_pts(&text, "x.pts");
    }

    #[test]
    fn pts_round_trip(points in proptest::collection::vec([finite(), finite()], N_PTS)) {
        let points: Vec<[f64; 2]> = points;
        let back = parse_pts(&pts_text(&points), "p.pts").unwrap();
        // The file is 1-based, the points returned 0-based.
        let expected: Vec<[f64; 2]> = points.iter().map(|p| [p[0] - 1.0, p[1] - 1.0]).collect();
        prop_assert_eq!(back, expected);
    }

    #[test]
    fn a_mutated_pts_parses_or_names_a_line(
        points in proptest::collection::vec([finite(), finite()], N_PTS),
        at in any::<usize>(),
        m in mutation(),
    ) {
        let text = mutate(&pts_text(&points), at, &m);
        match parse_pts(&text, "p.pts") {
            Ok(p) => prop_assert_eq!(p.len(), N_PTS),
            Err(PtsError::Syntax { line, .. }) => {
                // End-of-file errors name the line after the last one.
                prop_assert!(line >= 1 && line <= n_lines(&text) + 1, "line {} of {}", line, n_lines(&text));
            }
            Err(e) => prop_assert!(false, "unexpected {}", e),
        }
    }
}

// ---------------------------------------------------------------------------------------
// init files
// ---------------------------------------------------------------------------------------

fn init_strategy() -> impl Strategy<Value = Init> {
    (
        [finite(), finite(), finite()],
        (finite(), finite(), 0.01f64..100.0),
        proptest::collection::vec(finite(), 0..=9),
        proptest::collection::vec(finite(), 0..=14),
        proptest::option::of((1.0f64..5000.0, finite(), finite())),
    )
        .prop_map(|(r, t, animation, shape_units, cam)| Init {
            rotation_deg: (r[0], r[1], r[2]),
            translation: t,
            animation,
            shape_units,
            camera: cam.map(|(focal, cx, cy)| facetrack::model::Camera { focal, cx, cy }),
        })
}

proptest! {
    #![proptest_config(config(128))]

    #[test]
    fn init_never_panics(text in "(\\PC|\n|[(),:\\[\\]]){0,200}") {
        let _ = Init::parse(&text, Path::new("x.ron"));
    }

    #[test]
    fn init_round_trips_through_its_writer(init in init_strategy()) {
        let dir = std::env::temp_dir().join(format!("ft-prop-init-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("init.ron");
        init.write(&p).unwrap();
        let back = Init::read(&p).unwrap();
        prop_assert_eq!(back, init);
    }

    #[test]
    fn a_mutated_init_parses_or_names_a_line(init in init_strategy(), at in any::<usize>(), m in mutation()) {
        let text = ron::ser::to_string_pretty(&init, ron::ser::PrettyConfig::default()).unwrap();
        let text = mutate(&text, at, &m);
        match Init::parse(&text, Path::new("i.ron")) {
            Ok(_) => {}
            Err(InitError::Parse { line, col, .. }) => {
                prop_assert!(line >= 1 && line <= n_lines(&text) + 1, "line {} of {}", line, n_lines(&text));
                prop_assert!(col >= 1);
            }
            Err(InitError::Invalid { message, .. }) => {
                // Range errors name the line of their field.
                let line: usize = message
                    .strip_prefix("line ")
                    .and_then(|m| m.split(':').next())
                    .and_then(|n| n.parse().ok())
                    .unwrap_or_else(|| panic!("no line in `{message}`"));
                prop_assert!(line >= 1 && line <= n_lines(&text));
            }
            Err(e) => prop_assert!(false, "unexpected {}", e),
        }
    }
}

// ---------------------------------------------------------------------------------------
// states.csv
// ---------------------------------------------------------------------------------------

fn row_strategy() -> impl Strategy<Value = StateRow> {
    (
        0u64..1000,
        0usize..Status::ALL.len(),
        proptest::collection::vec(finite(), N_STATE),
        [finite(), finite(), finite()],
        proptest::collection::vec([-5000.0f64..5000.0, -5000.0f64..5000.0], N_VERTICES),
    )
        .prop_map(|(frame, s, state, residuals, vertices)| StateRow {
            frame,
            status: Status::ALL[s],
            state: state.try_into().unwrap(),
            residuals,
            vertices,
        })
}

fn csv_text(rows: &[StateRow]) -> String {
    let mut s = states_csv::header() + "\n";
    for r in rows {
        states_csv::format_row(r, &mut s);
    }
    s
}

proptest! {
    #![proptest_config(config(64))]

    #[test]
    fn states_never_panic(text in "(\\PC|\n|[,0-9.a-z]){0,300}") {
        let _ = states_csv::parse_states(&text, "x.csv");
    }

    #[test]
    fn states_written_read_back_and_rewrite_identically(
        mut rows in proptest::collection::vec(row_strategy(), 1..4),
    ) {
        for (i, r) in rows.iter_mut().enumerate() {
            r.frame = r.frame * 4 + i as u64 * 4000;
        }
        let text = csv_text(&rows);
        let back = states_csv::parse_states(&text, "s.csv").unwrap();
        prop_assert_eq!(back.len(), rows.len());
        for (a, b) in rows.iter().zip(&back) {
            prop_assert_eq!(a.frame, b.frame);
            prop_assert_eq!(a.status, b.status);
            for (x, y) in a.state.iter().zip(&b.state) {
                prop_assert!((x - y).abs() <= 1e-9 * x.abs().max(1.0), "{} vs {}", x, y);
            }
            for (p, q) in a.vertices.iter().zip(&b.vertices) {
                prop_assert!((p[0] - q[0]).abs() <= 5.1e-5 && (p[1] - q[1]).abs() <= 5.1e-5);
            }
        }
        // What was read writes out to the same text: the writer's output is a fixed point.
        prop_assert_eq!(csv_text(&back), text);
    }

    #[test]
    fn a_mutated_states_file_parses_or_names_a_line(row in row_strategy(), at in any::<usize>(), m in mutation()) {
        let text = mutate(&csv_text(&[row]), at, &m);
        match states_csv::parse_states(&text, "s.csv") {
            Ok(_) => {}
            Err(CsvError::Empty { .. }) => prop_assert!(text.trim().is_empty()),
            Err(e) => {
                let msg = e.to_string();
                let line: usize = msg
                    .strip_prefix("s.csv:")
                    .and_then(|m| m.split(':').next())
                    .and_then(|n| n.parse().ok())
                    .unwrap_or_else(|| panic!("no line in `{msg}`"));
                prop_assert!(line >= 1 && line <= n_lines(&text), "{}", msg);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// trained-model files
// ---------------------------------------------------------------------------------------

const MAGIC: &[u8] = b"facetrack-trained-model\n";

fn face_model() -> Option<facetrack::model::FaceModel> {
    facetrack::model::FaceModel::load_default(None).ok()
}

proptest! {
    #![proptest_config(config(48))]

    /// Arbitrary bytes after the signature and version (a header length, a header that
    /// may be JSON, a payload): loading fails with an error naming the file, never panics
    /// and never allocates what a header claims before checking the file's size.
    #[test]
    fn trained_model_loader_never_panics(
        version in prop_oneof![Just(1u32), any::<u32>()],
        hlen in prop_oneof![Just(None), any::<u64>().prop_map(Some)],
        header in prop_oneof![
            "\\PC{0,60}",
            Just("{\"model_sha256\": \"x\"}".to_string()),
            Just("{}".to_string()),
        ],
        tail in proptest::collection::vec(any::<u8>(), 0..64),
        signature in any::<bool>(),
    ) {
        let Some(model) = face_model() else {
            eprintln!("no Candide-3 model (FACETRACK_MODEL): skipping the trained-model loader property");
            return Ok(());
        };
        let mut bytes = if signature { MAGIC.to_vec() } else { b"facetrack-trained-modeX\n".to_vec() };
        bytes.extend_from_slice(&version.to_le_bytes());
        bytes.extend_from_slice(&hlen.unwrap_or(header.len() as u64).to_le_bytes());
        bytes.extend_from_slice(header.as_bytes());
        bytes.extend_from_slice(&tail);
        let dir = std::env::temp_dir().join(format!("ft-prop-store-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("m.ftm");
        std::fs::write(&p, &bytes).unwrap();
        let e = match facetrack::track::store::load(&model, &p) {
            Ok(_) => panic!("a tracker from {bytes:?}"),
            Err(e) => e.to_string(),
        };
        prop_assert!(e.starts_with(&p.display().to_string()), "{}", e);
    }
}

// ---------------------------------------------------------------------------------------
// messages
// ---------------------------------------------------------------------------------------

fn frame_header() -> impl Strategy<Value = FrameHeader> {
    let side = prop_oneof![
        0u32..64,
        Just(MAX_FRAME_SIDE),
        Just(MAX_FRAME_SIDE + 1),
        any::<u32>()
    ];
    (
        prop_oneof![Just(7u64), any::<u64>()],
        any::<u64>(),
        side.clone(),
        side.clone(),
        side,
        prop_oneof![0u32..5, any::<u32>()],
        prop_oneof![0u64..5000, any::<u64>()],
    )
        .prop_map(
            |(run_id, seq, width, height, stride, format, payload_len)| FrameHeader {
                run_id,
                seq,
                t_capture_ns: 0,
                width,
                height,
                stride,
                format,
                payload_len,
            },
        )
}

proptest! {
    #![proptest_config(config(512))]

    /// A frame header is accepted only when it is this run's, its length is the slice's
    /// and its rows fit in that slice.
    #[test]
    fn frame_validation_accepts_only_what_fits(h in frame_header(), slice in prop_oneof![0usize..5000, any::<usize>()]) {
        if let Ok(format) = validate_frame(&h, slice, RunId(7)) {
            prop_assert_eq!(h.run_id, 7);
            prop_assert_eq!(h.payload_len, slice as u64);
            prop_assert!(h.width >= 1 && h.height >= 1);
            let row = u64::from(h.width) * u64::from(format.channels());
            prop_assert!(u64::from(h.stride) >= row);
            prop_assert!(u64::from(h.stride) * u64::from(h.height - 1) + row <= slice as u64);
        }
        if let Ok(format) = facetrack::pipeline::messages::validate_frame(&h, slice) {
            let row = u64::from(h.width) * format.channels() as u64;
            prop_assert!(u64::from(h.stride) * u64::from(h.height - 1) + row <= slice as u64);
        }
    }

    #[test]
    fn patch_and_reference_validation_never_trust_the_length(
        seq in any::<u64>(),
        sfi in prop_oneof![0u32..4, any::<u32>()],
        len in prop_oneof![0u32..8000, any::<u32>()],
        payload in 0usize..8000,
        expected in 0usize..8000,
        alpha in prop_oneof![0.0f32..=1.0, any::<f32>()],
    ) {
        let p = PatchHeader { run_id: 1, seq, sfi, stage_iter: 0, len, outside: 0 };
        if validate_patch(&p, payload, expected).is_ok() {
            prop_assert!(len as usize == payload && payload == expected && len <= MAX_PATCH_LEN && sfi < 3);
        }
        let mut m = PatchMsg::zeroed();
        m.header = p;
        match m.values() {
            Ok(v) => prop_assert!(v.len() == len as usize && v.len() <= MAX_SFI_VALUES),
            Err(e) => prop_assert!(len as usize > MAX_SFI_VALUES, "{}", e),
        }
        let r = RefUpdateHeader { run_id: 1, seq, sfi, len, alpha, _pad: 0 };
        if validate_ref_update(&r, payload, 1, expected).is_ok() {
            prop_assert!(sfi == 1 && len as usize == payload);
            prop_assert!(payload == 0 || payload == expected);
            prop_assert!((0.0..=1.0).contains(&alpha));
        }
    }

    #[test]
    fn state_validation_checks_run_and_status(
        run in any::<u64>(),
        expected in any::<u64>(),
        status in prop_oneof![0u32..8, any::<u32>()],
        b in proptest::collection::vec(prop_oneof![finite(), Just(f64::NAN), Just(f64::INFINITY)], N_STATE),
    ) {
        let mut m = StateMsg::new(run, 3, b.try_into().unwrap());
        m.status = status;
        match m.validate(expected) {
            Ok(s) => {
                prop_assert_eq!(run, expected);
                prop_assert_eq!(facetrack::pipeline::messages::status_code(s), status);
            }
            Err(e) => {
                let e = e.to_string();
                prop_assert!(e.starts_with("state 3: "), "{}", e);
                prop_assert!(run != expected || e.contains(&format!("unknown status code {status}")), "{}", e);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------
// Landmark references (eval/ref/*.csv)
// ---------------------------------------------------------------------------------------

fn reference_text() -> String {
    std::fs::read_to_string(root().join("eval/ref/single_face.mp4.mediapipe.csv")).unwrap()
}

proptest! {
    #![proptest_config(config(128))]

    #[test]
    fn landmark_reference_never_panics_on_arbitrary_text(text in "(\\PC|\n|#|,|[0-9 .x-]){0,600}") {
        let _ = facetrack::eval::landmarks::parse_reference(&text, "r.csv");
    }

    #[test]
    fn a_mutated_reference_parses_or_names_a_line_in_the_file(
        at in any::<usize>(),
        m in mutation(),
    ) {
        use facetrack::eval::landmarks::{parse_reference, LandmarksError as E};
        let text = mutate(&reference_text(), at, &m);
        match parse_reference(&text, "r.csv") {
            Ok(_) => {}
            Err(
                E::Header { line, .. }
                | E::FieldCount { line, .. }
                | E::Field { line, .. }
                | E::PartialFace { line, .. }
                | E::Degenerate { line, .. }
                | E::FrameOrder { line, .. }
                | E::ImageSize { line, .. },
            ) => {
                prop_assert!(line >= 1 && line <= n_lines(&text), "line {} of {}", line, n_lines(&text));
            }
            Err(E::Empty { .. }) => prop_assert!(text.lines().all(|l| l.trim().is_empty() || l.trim_start().starts_with('#'))),
            Err(e) => prop_assert!(false, "unexpected {}", e),
        }
    }
}
