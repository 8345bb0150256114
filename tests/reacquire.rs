//! Loss of track, shot cuts and re-acquisition on real clips (`tools/fetch-samples`).
//!
//! The frames below were labelled by looking at the clips (every tenth frame and the
//! frames around each change, written out as PNG):
//!
//! - face_noface.mov (169 frames): a man talking to the camera in frames 0–71; frame 72 is
//!   a cut (72 a blend, 73 the title), then the "Caminandes" cartoon title, clouds and
//!   letters, to the end. The face detector finds faces *without eyes* on the letters.
//! - noface_face.mov (169 frames): the same cartoon title in frames 0–95, the cut to the
//!   man at frame 96, who talks to frame 167; frame 168 cuts to the title again.
//! - Megamind.avi (270 frames): frame 0 black, then four shots starting at frames 1, 98,
//!   154 and 200 (a woman, a man, the woman, the man close up). The nose tip, marked by
//!   eye on frames of each shot ([`MEGAMIND_NOSE`]), is where the acquired face must be.

use std::path::Path;

use facetrack::app::session::SessionOptions;
use facetrack::app::{initialise::InitSource, track_video, TrackOptions, TrackSummary};
use facetrack::io::samples_dir;
use facetrack::io::states_csv::{read_states, StateRow, Status};
use facetrack::track::TrackerConfig;

fn track(clip: &str, name: &str) -> (TrackSummary, Vec<StateRow>, Vec<serde_json::Value>) {
    let input = samples_dir().join(clip);
    assert!(
        input.exists(),
        "{} is missing: run tools/fetch-samples",
        input.display()
    );
    let out = std::env::temp_dir().join(format!("ft-reacq-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let s = track_video(&TrackOptions {
        input,
        init: InitSource::Auto,
        out: out.clone(),
        model: None,
        config: TrackerConfig::default(),
        save_model: None,
        load_model: None,
        pose_noise: None,
        max_frames: None,
        overlay: None,
        session: SessionOptions::default(),
        jsonl: true,
    })
    .unwrap_or_else(|e| panic!("tracking {clip}: {e}"));
    let rows = read_states(&s.states).unwrap();
    let events = std::fs::read_to_string(&s.events)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // states.jsonl has the same frames and statuses as states.csv.
    let jsonl = std::fs::read_to_string(out.join("states.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = jsonl
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), rows.len());
    for (l, r) in lines.iter().zip(&rows) {
        assert_eq!(l["frame"].as_u64(), Some(r.frame));
        assert_eq!(l["status"].as_str(), Some(r.status.as_str()));
        assert_eq!(
            l["b"][5].is_null(),
            r.state[5].is_nan(),
            "frame {}",
            r.frame
        );
    }
    let _ = std::fs::remove_dir_all(Path::new(&out));
    (s, rows, events)
}

/// Every input frame exactly once, in order.
fn assert_every_frame_once(rows: &[StateRow], frames: u64) {
    let got: Vec<u64> = rows.iter().map(|r| r.frame).collect();
    assert_eq!(got, (0..frames).collect::<Vec<_>>());
}

fn status(rows: &[StateRow], f: u64) -> Status {
    rows[f as usize].status
}

fn is_face(s: Status) -> bool {
    matches!(
        s,
        Status::Init | Status::Tracked | Status::Reacquired | Status::Corrected
    )
}

#[test]
fn the_face_leaves_and_the_cartoon_is_never_tracked() {
    let (s, rows, _) = track("face_noface.mov", "fnf");
    assert_every_frame_once(&rows, 169);
    assert_eq!(status(&rows, 0), Status::Init);
    for f in 1..72 {
        assert_eq!(status(&rows, f), Status::Tracked, "frame {f}");
    }
    for f in 72..169 {
        assert_eq!(
            status(&rows, f),
            Status::Lost,
            "frame {f}: the title is not a face"
        );
        assert!(rows[f as usize].state.iter().all(|v| v.is_nan()));
    }
    assert_eq!(s.lost, 97);
    assert_eq!(s.cuts, vec![72, 73]);
}

#[test]
fn the_face_that_appears_is_acquired_within_three_frames() {
    let (s, rows, events) = track("noface_face.mov", "nff");
    assert_every_frame_once(&rows, 169);
    for f in 0..96 {
        assert_eq!(status(&rows, f), Status::Lost, "frame {f}: no face yet");
    }
    let first = (96..169).find(|&f| is_face(status(&rows, f))).unwrap();
    assert!(
        first <= 98,
        "acquired at frame {first}, first visible at 96"
    );
    assert_eq!(status(&rows, first), Status::Init, "the first acquisition");
    for f in first + 1..168 {
        assert_eq!(status(&rows, f), Status::Tracked, "frame {f}");
    }
    // The cut back to the title ends the track.
    assert_eq!(status(&rows, 168), Status::Lost);
    assert_eq!(s.cuts, vec![96, 168]);
    assert_eq!(events[0]["event"], "lost");
    assert_eq!(events[0]["reason"], "no face on the first frame");
}

/// Megamind.avi: the nose tip (pixels) marked by eye on frames of each shot; the faces
/// are 150–330 px wide.
const MEGAMIND_NOSE: [(u64, [f64; 2]); 8] = [
    (50, [300.0, 285.0]),
    (98, [470.0, 225.0]),
    (120, [460.0, 280.0]),
    (140, [480.0, 270.0]),
    (160, [285.0, 245.0]),
    (190, [345.0, 272.0]),
    (230, [378.0, 295.0]),
    (260, [410.0, 265.0]),
];

/// Candide-3's nose tip (iBUG landmark 30).
const NOSE_TIP: usize = 5;

#[test]
fn each_shot_cut_is_found_and_its_face_acquired_within_three_frames() {
    let (s, rows, events) = track("Megamind.avi", "mm");
    assert_every_frame_once(&rows, 270);
    assert_eq!(s.cuts, vec![1, 98, 154, 200], "the four cuts and no other");
    assert_eq!(status(&rows, 0), Status::Lost, "frame 0 is black");
    for &cut in &s.cuts {
        let got = (cut..cut + 3).find(|&f| is_face(status(&rows, f)));
        assert!(got.is_some(), "no face within 3 frames of the cut at {cut}");
        // The track before the cut ended at the cut: the cut's frame is not `tracked`.
        assert_ne!(status(&rows, cut), Status::Tracked, "frame {cut}");
    }
    // Statuses and events agree: an acquisition event for every init/reacquired row, and
    // each acquisition event's status is its row's (`corrected` where a landmark check
    // ended the track there).
    let acquired: Vec<u64> = rows
        .iter()
        .filter(|r| matches!(r.status, Status::Init | Status::Reacquired))
        .map(|r| r.frame)
        .collect();
    let from_events: Vec<(u64, String)> = events
        .iter()
        .filter(|e| e["event"] == "acquired")
        .map(|e| {
            let frame = e["frame"].as_u64().unwrap();
            (frame, e["status"].as_str().unwrap().to_string())
        })
        .collect();
    for (frame, st) in &from_events {
        assert_eq!(status(&rows, *frame).as_str(), st, "frame {frame}");
    }
    let from_events: Vec<u64> = from_events
        .iter()
        .filter(|(_, st)| st != "corrected")
        .map(|(f, _)| *f)
        .collect();
    assert_eq!(acquired, from_events);
    assert_eq!(acquired[0], 1);
    assert_eq!(status(&rows, 1), Status::Init);
    // Most of the clip is followed: at most 5 % of the frames lost.
    assert!(s.lost * 20 <= 270, "{} frames lost", s.lost);
    // What is followed is the face: the model's nose tip within 35 px of the marked one
    // (a track of the hair above the man's face in shot 2 was 130 px off).
    for (f, [x, y]) in MEGAMIND_NOSE {
        let r = &rows[f as usize];
        assert!(is_face(r.status), "frame {f}: {:?}", r.status);
        let [vx, vy] = r.vertices[NOSE_TIP];
        let d = (vx - x).hypot(vy - y);
        assert!(
            d <= 35.0,
            "frame {f}: the nose tip is at ({vx:.0}, {vy:.0}), {d:.0} px from the marked ({x}, {y})"
        );
    }
}
