//! The bad-input corpus: every file in `tests/bad_input/*.case` is one bad input run
//! through the real `facetrack` binary, which must fail with exit status 1, without a
//! panic, and with one clear error holding every expected fragment (file, line or frame,
//! what was expected, what to do). The case format is described in
//! `tests/bad_input/README.md`.
//!
//! Bad messages are checked at library level below: the receiving validation functions
//! and, over real shared memory, the frame subscriber that rejects and counts them.

use std::path::{Path, PathBuf};
use std::process::Command;

use facetrack::pipeline::ipc::{
    open_frame_service, service_name, FrameHeader, FrameRejection, IpcNode, RunId, ServiceConfig,
};
use facetrack::pipeline::messages::{
    validate_patch, MessageError, PatchHeader, PatchMsg, StateMsg, MAX_SFI_VALUES,
};

/// One parsed `.case` file.
#[derive(Debug, Default)]
struct Case {
    name: String,
    ext: String,
    args: String,
    base: String,
    edits: Vec<(usize, String, String)>,
    truncate: Option<usize>,
    expect: Vec<String>,
    body: Vec<u8>,
}

fn corpus_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/bad_input")
}

fn parse_case(path: &Path) -> Case {
    let bytes = std::fs::read(path).unwrap();
    let name = path.file_stem().unwrap().to_string_lossy().to_string();
    let (head, body) = match find(&bytes, b"\n---\n") {
        Some(i) => (&bytes[..i + 1], bytes[i + 5..].to_vec()),
        None => (&bytes[..], Vec::new()),
    };
    let mut c = Case {
        name,
        base: "literal".into(),
        body,
        ..Case::default()
    };
    let head = String::from_utf8(head.to_vec()).unwrap();
    for (i, line) in head.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = || panic!("{}:{}: not a case line: `{line}`", path.display(), i + 1);
        let Some((key, value)) = line.split_once(':') else {
            bad()
        };
        let value = value.trim().to_string();
        match key {
            "ext" => c.ext = value,
            "args" => c.args = value,
            "base" => c.base = value,
            "expect" => c.expect.push(value),
            "truncate" => c.truncate = Some(value.parse().unwrap_or_else(|_| bad())),
            "edit" => {
                // LINE "OLD" => "NEW"
                let (n, rest) = value.split_once(' ').unwrap_or_else(|| bad());
                let rest = rest.trim();
                let inner = rest
                    .strip_prefix('"')
                    .and_then(|r| r.strip_suffix('"'))
                    .unwrap_or_else(|| bad());
                let (old, new) = inner.split_once("\" => \"").unwrap_or_else(|| bad());
                c.edits.push((
                    n.parse().unwrap_or_else(|_| bad()),
                    old.to_string(),
                    new.to_string(),
                ));
            }
            _ => bad(),
        }
    }
    assert!(!c.args.is_empty(), "{}: no `args:`", path.display());
    assert!(!c.expect.is_empty(), "{}: no `expect:`", path.display());
    c
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// The Candide-3 model the tests derive bad models from, if there is one.
fn model_path() -> Option<PathBuf> {
    let candidates = [
        std::env::var_os("FACETRACK_MODEL").map(PathBuf::from),
        Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("models/candide3.wfm")),
        Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/models/candide3.wfm")),
    ];
    candidates.into_iter().flatten().find(|p| p.is_file())
}

fn video() -> PathBuf {
    let v = facetrack::io::samples_dir().join("single_face.mp4");
    assert!(
        v.is_file(),
        "{} is missing: fetch the sample media with tools/fetch-samples",
        v.display()
    );
    // Absolute: the binary runs in the case's folder.
    v.canonicalize().unwrap()
}

/// A fixed pseudo-random byte sequence (the crate's generator).
fn noise(n: usize) -> Vec<u8> {
    let mut g = facetrack::rng::SplitMix64::new(0x5eed);
    (0..n).map(|_| g.next_u64() as u8).collect()
}

const MAGIC: &[u8] = b"facetrack-trained-model\n";

/// A trained-model file: signature, `version`, then `header` as its JSON header.
fn trained(version: u32, header: &[u8], claimed_len: Option<u64>) -> Vec<u8> {
    let mut b = MAGIC.to_vec();
    b.extend_from_slice(&version.to_le_bytes());
    b.extend_from_slice(&claimed_len.unwrap_or(header.len() as u64).to_le_bytes());
    b.extend_from_slice(header);
    b
}

/// A well-formed header naming a model other than the real one.
fn foreign_header() -> Vec<u8> {
    use facetrack::track::store::Header;
    let mut b0 = [0.0; facetrack::model::N_STATE];
    b0[5] = 4.5;
    let h = Header {
        model_sha256: "0".repeat(64),
        config: facetrack::track::TrackerConfig::default(),
        b0,
        shape_units: vec![],
        camera: facetrack::model::Camera::for_image(640, 480),
        sfis: vec![],
    };
    serde_json::to_vec(&h).unwrap()
}

/// Writes the case's bad input into `dir`; returns `{file}` (None: skip the case).
fn materialise(c: &Case, dir: &Path) -> Option<PathBuf> {
    let file = dir.join(format!("{}.{}", c.name, c.ext));
    let content: Vec<u8> = match c.base.as_str() {
        "literal" => c.body.clone(),
        "model" => {
            let Some(m) = model_path() else {
                eprintln!(
                    "SKIPPED {}: no Candide-3 model (set FACETRACK_MODEL to candide3.wfm)",
                    c.name
                );
                return None;
            };
            let text = String::from_utf8_lossy(&std::fs::read(&m).unwrap()).to_string();
            let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
            for (n, old, new) in &c.edits {
                let l = &mut lines[n - 1];
                assert!(
                    l.contains(old.as_str()),
                    "{}: line {n} of {} is `{l}`, without `{old}`: is this Candide-3.1.6?",
                    c.name,
                    m.display()
                );
                *l = l.replacen(old.as_str(), new, 1);
            }
            if let Some(t) = c.truncate {
                lines.truncate(t);
            }
            (lines.join("\n") + "\n").into_bytes()
        }
        "missing" => return Some(file),
        "empty" => Vec::new(),
        "random-bytes" => noise(4096),
        "video-head" => std::fs::read(video()).unwrap()[..4096].to_vec(),
        "zero-frame-video" => {
            use facetrack::video::{Codec, VideoWriter};
            VideoWriter::create(&file, 25.0, 64, 48, Codec::Ffv1)
                .unwrap()
                .finish()
                .unwrap();
            return Some(file);
        }
        "unknown-codec-video" => {
            // A one-frame FFV1 AVI whose codec tags are overwritten with one no decoder has.
            use facetrack::video::{Codec, VideoWriter};
            let mut w = VideoWriter::create(&file, 25.0, 64, 48, Codec::Ffv1).unwrap();
            let frame = facetrack::frame::Frame {
                width: 64,
                height: 48,
                stride: 64 * 3,
                format: facetrack::frame::PixelFormat::Bgr8,
                data: vec![128; 64 * 48 * 3],
            };
            w.write(frame.view().unwrap()).unwrap();
            w.finish().unwrap();
            let mut bytes = std::fs::read(&file).unwrap();
            let mut patched = 0;
            while let Some(i) = find(&bytes, b"FFV1") {
                bytes[i..i + 4].copy_from_slice(b"QQQ9");
                patched += 1;
            }
            assert!(patched > 0, "no FFV1 tag in the AVI");
            bytes
        }
        "trained-version" => trained(99, b"{}", None),
        "trained-hash" => trained(1, &foreign_header(), None),
        "trained-truncated" => trained(1, b"{\"model_sha256\":", Some(1000)),
        b => panic!("{}: unknown base `{b}`", c.name),
    };
    std::fs::write(&file, content).unwrap();
    Some(file)
}

fn expand(s: &str, file: &Path, dir: &Path) -> String {
    let model = model_path().map(|p| p.display().to_string());
    let mut s = s
        .replace("{file}", &file.display().to_string())
        .replace("{out}", &dir.join("out").display().to_string())
        .replace("{init}", &dir.join("good-init.ron").display().to_string())
        .replace("{dir}", &dir.display().to_string());
    if s.contains("{video}") {
        s = s.replace("{video}", &video().display().to_string());
    }
    if s.contains("{model}") {
        s = s.replace("{model}", model.as_deref().expect("a model file"));
    }
    s
}

/// Runs one case; returns a description of what is wrong, if anything.
fn run_case(c: &Case, root: &Path) -> Option<Result<(), String>> {
    let dir = root.join(&c.name);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("good-init.ron"),
        "Init(rotation_deg: (0, 0, 0), translation: (0, 0, 4.5))\n",
    )
    .unwrap();
    let command = c.args.split(' ').next().unwrap_or("");
    if model_path().is_none() && matches!(command, "track" | "eval") {
        eprintln!(
            "SKIPPED {}: `facetrack {command}` needs the Candide-3 model (set FACETRACK_MODEL to candide3.wfm)",
            c.name
        );
        return None;
    }
    let file = materialise(c, &dir)?;
    let args: Vec<String> = c
        .args
        .split(' ')
        .filter(|a| !a.is_empty())
        .map(|a| expand(a, &file, &dir))
        .collect();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_facetrack"));
    cmd.args(&args).current_dir(&dir);
    if let Some(m) = model_path() {
        cmd.env("FACETRACK_MODEL", m);
    }
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let mut problems = Vec::new();
    if out.status.code() != Some(1) {
        problems.push(format!("exit status {:?}, expected 1", out.status));
    }
    if stderr.contains("panicked") {
        problems.push("it panicked".to_string());
    }
    for e in &c.expect {
        let e = expand(e, &file, &dir);
        if !stderr.contains(&e) {
            problems.push(format!("stderr lacks `{e}`"));
        }
    }
    Some(if problems.is_empty() {
        Ok(())
    } else {
        Err(format!(
            "{}: {}\n  facetrack {}\n  stderr: {}",
            c.name,
            problems.join("; "),
            args.join(" "),
            stderr.trim_end()
        ))
    })
}

#[test]
fn every_bad_input_gives_one_clear_error() {
    let mut cases: Vec<PathBuf> = std::fs::read_dir(corpus_dir())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "case"))
        .collect();
    cases.sort();
    assert!(cases.len() >= 25, "the corpus has {} cases", cases.len());
    let root = std::env::temp_dir().join(format!("ft-bad-input-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (mut passed, mut skipped, mut failures) = (0, 0, Vec::new());
    for p in &cases {
        let c = parse_case(p);
        match run_case(&c, &root) {
            None => skipped += 1,
            Some(Ok(())) => passed += 1,
            Some(Err(e)) => failures.push(e),
        }
    }
    eprintln!(
        "bad-input corpus: {passed} passed, {skipped} skipped, {} failed",
        failures.len()
    );
    assert!(failures.is_empty(), "\n{}", failures.join("\n\n"));
    std::fs::remove_dir_all(&root).ok();
}

// ---------------------------------------------------------------------------------------
// Messages: checked by the receiver, never trusted.
// ---------------------------------------------------------------------------------------

/// Frames whose header claims more bytes than the sample carries, or another run's id,
/// sent over real shared memory: the subscriber drops and counts each one and hands out
/// only the good frame after them.
#[test]
fn bad_frame_headers_are_rejected_and_counted_by_the_receiver() {
    let run = RunId::generate();
    let node = IpcNode::new(run, "capture", 4).unwrap();
    let cfg = ServiceConfig {
        buffer_size: 8,
        ..ServiceConfig::default()
    };
    let sub = node.frame_subscriber("capture", "frames", &cfg).unwrap();
    let name = service_name(run, "capture", "frames").unwrap();
    // A publisher that writes whatever header it is given (the stages' publisher refuses).
    let raw = open_frame_service(node.raw(), &name, &cfg)
        .unwrap()
        .publisher_builder()
        .initial_max_slice_len(64)
        .max_loaned_samples(2)
        .create()
        .unwrap();
    let good = FrameHeader {
        run_id: run.0,
        seq: 0,
        t_capture_ns: 1,
        width: 4,
        height: 4,
        stride: 4,
        format: 1,
        payload_len: 16,
    };
    let sent = [
        // Claims 4096 bytes; 16 arrive.
        FrameHeader {
            seq: 1,
            payload_len: 4096,
            ..good
        },
        // Claims 16 (true) but its geometry needs 64.
        FrameHeader {
            seq: 2,
            width: 8,
            height: 8,
            stride: 8,
            ..good
        },
        // Another run's frame.
        FrameHeader {
            seq: 3,
            run_id: run.0 ^ 0xdead,
            ..good
        },
        FrameHeader { seq: 4, ..good },
    ];
    for h in &sent {
        let mut s = raw.loan_slice_uninit(16).unwrap();
        *s.user_header_mut() = *h;
        s.write_from_fn(|i| i as u8).send().unwrap();
    }
    let f = sub.receive().unwrap().expect("the good frame");
    assert_eq!(f.seq(), 4);
    assert_eq!(f.bytes().len(), 16);
    assert_eq!(sub.rejected(), 3, "three bad frames counted");
    assert_eq!(
        sub.last_rejection(),
        Some(FrameRejection::RunIdMismatch {
            expected: run.0,
            got: run.0 ^ 0xdead
        })
    );
    drop(f);
    assert!(sub.receive().unwrap().is_none());
    assert_eq!(sub.rejected(), 3);
    // Each rejection's message says what the header claimed and what arrived.
    let v = |h: &FrameHeader| facetrack::pipeline::ipc::validate_frame(h, 16, run).unwrap_err();
    assert_eq!(
        v(&sent[0]).to_string(),
        "payload_len 4096 differs from the sample's 16 bytes"
    );
    assert_eq!(
        v(&sent[1]).to_string(),
        "8x8 with stride 8 needs 64 bytes but the payload has 16"
    );
    assert_eq!(
        v(&sent[2]).to_string(),
        format!(
            "run id {:016x} is not this run's {:016x}",
            run.0 ^ 0xdead,
            run.0
        )
    );
}

/// A patch header claiming more values than arrived, or than a message can hold.
#[test]
fn patch_headers_claiming_more_than_their_payload_are_rejected() {
    let h = PatchHeader {
        run_id: 1,
        seq: 9,
        sfi: 2,
        stage_iter: 0,
        len: 3568,
        outside: 0,
    };
    assert_eq!(
        validate_patch(&h, 100, 3568).unwrap_err().to_string(),
        "patch 9 (SFI 2): header says 3568 values, 100 arrived"
    );
    let mut m = PatchMsg::zeroed();
    m.header = PatchHeader { len: u32::MAX, ..h };
    assert_eq!(
        m.values().unwrap_err().to_string(),
        format!("patch 9 (SFI 2): header says 4294967295 values, a message holds at most {MAX_SFI_VALUES}")
    );
}

/// A state of another run, or with an unknown status, is refused with the frame number.
#[test]
fn state_messages_of_another_run_are_rejected() {
    let mut m = StateMsg::new(0x11, 5, [0.0; facetrack::model::N_STATE]);
    assert_eq!(
        m.validate(0x22).unwrap_err(),
        MessageError::State {
            seq: 5,
            reason: "run 0x11, expected 0x22".into()
        }
    );
    m.status = 77;
    assert_eq!(
        m.validate(0x11).unwrap_err().to_string(),
        "state 5: unknown status code 77"
    );
}

/// Non-finite states arriving at the reference-update stage (the receiver that closes
/// each frame) are refused: the frame is `lost` (with no estimate: a non-finite state, as
/// `facetrack track` writes it), no reference update is sent after it, and the track ends
/// (here without re-acquisition: every later frame is `lost` too, closed without a seed).
/// A state of another tracker epoch than the one seeded is a protocol error.
#[test]
fn non_finite_states_are_rejected_and_counted_as_lost() {
    use facetrack::app::session::SessionOptions;
    use facetrack::io::states_csv::Status;
    use facetrack::model::{Camera, FaceModel, N_STATE};
    use facetrack::pipeline::messages::status_from_code;
    use facetrack::pipeline::stages::{FrameRef, FrameStep, ReferenceUpdate};
    use facetrack::track::{Tracker, TrackerConfig};
    use facetrack::video::VideoReader;

    let Some(model_file) = model_path() else {
        eprintln!("SKIPPED: no Candide-3 model (set FACETRACK_MODEL to candide3.wfm)");
        return;
    };
    let model = FaceModel::load(&model_file).unwrap();
    let mut reader = VideoReader::open(&video()).unwrap();
    let frames: Vec<_> = (0..5)
        .map(|_| reader.read_gray().unwrap().unwrap())
        .collect();
    let mut b0 = [0.0; N_STATE];
    b0[5] = 4.5;
    let (w, h) = (frames[0].width, frames[0].height);
    let camera = Camera::for_image(w, h);
    let tracker = Tracker::train(
        &model,
        &frames[0].view().unwrap(),
        &b0,
        &[],
        camera,
        TrackerConfig::default(),
    )
    .unwrap();
    let run = 0x5eed;
    let opts = SessionOptions {
        reacquire: false,
        ..SessionOptions::default()
    };
    let mut stage = ReferenceUpdate::new(&model, camera, TrackerConfig::default(), opts, run);
    let frame = |seq: u64| FrameRef::new(run, seq, 0, frames[seq as usize].clone());
    let f0 = stage.start(&frame(0), Some(tracker)).unwrap();
    assert_eq!(
        status_from_code(f0.finals[0].state.status),
        Some(Status::Init)
    );
    let seeded = |stage: &mut ReferenceUpdate, seq: u64| match stage.on_frame(&frame(seq)).unwrap()
    {
        FrameStep::Seed(s) => s,
        FrameStep::Closed(_) => panic!("frame {seq}: a face is followed, it is seeded"),
    };
    // Frame 1 tracked at b0 (the seed), its references sent whole.
    let seed = seeded(&mut stage, 1);
    assert_eq!(seed.b, b0);
    let out = stage.on_state(seed, &frame(1)).unwrap();
    assert_eq!(
        status_from_code(out.finals[0].state.status),
        Some(Status::Tracked)
    );
    assert_eq!(out.references.len(), 3);
    assert!(out.references.iter().all(|r| r.header.len > 0));
    // A state of another epoch than the seed's is refused.
    let seed = seeded(&mut stage, 2);
    let mut other = seed;
    other.epoch = 7;
    let err = stage.on_state(other, &frame(2)).unwrap_err().to_string();
    assert!(
        err.contains("state 2 of tracker 7, the frame was seeded with tracker 0"),
        "{err}"
    );
    // Frame 2 comes back non-finite: lost, no estimate, no reference update.
    let mut nan = seed;
    nan.b[7] = f64::NAN;
    let out = stage.on_state(nan, &frame(2)).unwrap();
    assert_eq!(
        status_from_code(out.finals[0].state.status),
        Some(Status::Lost)
    );
    assert!(out.finals[0].state.b.iter().all(|v| v.is_nan()));
    assert!(out.references.is_empty());
    // The track ended: frames 3 and 4 are closed at once, lost, without a seed.
    let mut lost = 1;
    for seq in 3..5 {
        match stage.on_frame(&frame(seq)).unwrap() {
            FrameStep::Closed(out) => {
                assert_eq!(
                    status_from_code(out.finals[0].state.status),
                    Some(Status::Lost)
                );
                assert!(out.references.is_empty());
                lost += 1;
            }
            FrameStep::Seed(_) => panic!("frame {seq} seeded after the track ended"),
        }
    }
    assert_eq!(lost, 3);
    assert_eq!(stage.last_seq(), 4);
}
