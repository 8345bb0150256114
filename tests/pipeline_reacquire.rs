//! Loss of track, shot cuts and re-acquisition inside the graph (`facetrack run`): on the
//! three real clips of `tests/reacquire.rs` (`tools/fetch-samples`), every graph gives
//! `facetrack track --init auto`'s rows: the same statuses (`init`, `tracked`, `lost`,
//! `reacquired`) on every frame, the same states and residuals, bit for bit, and the same
//! vertices (in process exactly; between processes through the message's f32 vertices,
//! within 1e-3 px). `tests/reacquire.rs` pins what those rows are (the face leaving, the
//! face appearing after a face-less frame 0, the four cuts of Megamind.avi and their
//! faces acquired within 3 frames), so the graph meets the same on every clip.
//!
//! Also: a stage killed after a re-acquisition (so that its successor must take over a
//! tracker that reference-update trained, and reference-update its session: the cut
//! detector's last frame, the epoch) ends with exactly the uninterrupted rows.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{bin, root, rows_written, run_ok, stage_pid, start_run, tmp};
use facetrack::io::samples_dir;
use facetrack::io::states_csv::{read_states, StateRow, Status};

fn clip(name: &str) -> PathBuf {
    let p = samples_dir().join(name);
    assert!(
        p.exists(),
        "{} is missing: run tools/fetch-samples",
        p.display()
    );
    p
}

/// `facetrack track --input CLIP --out OUT --correct-every 0` (`--init auto`, the
/// default): the paper's tracker, as the paper graphs run it.
fn track(clip: &Path, out: &Path) -> Vec<StateRow> {
    run_ok(
        bin()
            .arg("track")
            .arg("--input")
            .arg(clip)
            .arg("--out")
            .arg(out)
            .args(["--correct-every", "0"]),
    );
    read_states(&out.join("states.csv")).unwrap()
}

/// `facetrack run GRAPH --input CLIP --out OUT` without the overlay; returns the rows
/// and the launcher's output.
fn run_graph(graph: &str, clip: &Path, out: &Path) -> (Vec<StateRow>, String) {
    let text = run_ok(
        bin()
            .arg("run")
            .arg(root().join(graph))
            .arg("--input")
            .arg(clip)
            .arg("--out")
            .arg(out)
            .args(["--set", "sink.overlay=false"])
            .current_dir(root()),
    );
    (read_states(&out.join("states.csv")).unwrap(), text)
}

fn same(a: f64, b: f64) -> bool {
    a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan())
}

/// Asserts that `got` has `want`'s frames and statuses, its states and residuals bit
/// for bit, and its vertices within `vertex_tol` px (NaN where `want` has NaN).
fn assert_rows(what: &str, got: &[StateRow], want: &[StateRow], vertex_tol: f64) {
    assert_eq!(got.len(), want.len(), "{what}: rows");
    for (g, w) in got.iter().zip(want) {
        assert_eq!(g.frame, w.frame, "{what}");
        assert_eq!(g.status, w.status, "{what}: status of frame {}", w.frame);
        for (i, (p, q)) in g.state.iter().zip(&w.state).enumerate() {
            assert!(same(*p, *q), "{what}: frame {} b[{i}]: {p} vs {q}", w.frame);
        }
        for (i, (p, q)) in g.residuals.iter().zip(&w.residuals).enumerate() {
            assert!(
                same(*p, *q),
                "{what}: frame {} residual {i}: {p} vs {q}",
                w.frame
            );
        }
        for (p, q) in g.vertices.iter().zip(&w.vertices) {
            for a in 0..2 {
                let ok = if q[a].is_nan() {
                    p[a].is_nan()
                } else {
                    (p[a] - q[a]).abs() <= vertex_tol
                };
                assert!(ok, "{what}: frame {} vertex {p:?} vs {q:?}", w.frame);
            }
        }
    }
}

fn count(rows: &[StateRow], s: Status) -> usize {
    rows.iter().filter(|r| r.status == s).count()
}

/// The library's rows on `name`, then each graph's, compared.
fn graphs_match_track(name: &str, graphs: &[&str]) -> Vec<StateRow> {
    let input = clip(name);
    let d = tmp(&format!("greacq-{name}"));
    let want = track(&input, &d.join("track"));
    for (i, g) in graphs.iter().enumerate() {
        let t = Instant::now();
        let (got, text) = run_graph(g, &input, &d.join(format!("graph-{i}")));
        let tol = if g.contains("in-process") { 0.0 } else { 1e-3 };
        assert_rows(&format!("{name}, {g}"), &got, &want, tol);
        eprintln!(
            "{name}, {g}: {} rows as `facetrack track` ({} lost, {} reacquired), {:.1} s",
            got.len(),
            count(&got, Status::Lost),
            count(&got, Status::Reacquired),
            t.elapsed().as_secs_f64()
        );
        // Between processes, reference-update counts the lost frames (the health line
        // under the profile table).
        if !g.contains("in-process") && count(&got, Status::Lost) > 0 {
            assert!(text.contains("frame lost"), "{g}: health line:\n{text}");
        }
    }
    want
}

#[test]
fn the_face_leaving_is_lost_in_every_graph_as_in_track() {
    let rows = graphs_match_track(
        "face_noface.mov",
        &["pipelines/paper.ron", "pipelines/in-process.ron"],
    );
    assert_eq!(count(&rows, Status::Lost), 97);
}

#[test]
fn a_clip_without_a_face_on_frame_0_is_acquired_in_every_graph_as_in_track() {
    let rows = graphs_match_track(
        "noface_face.mov",
        &["pipelines/paper.ron", "pipelines/in-process.ron"],
    );
    assert_eq!(rows[0].status, Status::Lost);
    assert!(rows.iter().any(|r| r.status == Status::Init));
}

#[test]
fn shot_cuts_are_followed_in_every_graph_as_in_track() {
    let rows = graphs_match_track(
        "Megamind.avi",
        &[
            "pipelines/paper.ron",
            "pipelines/in-process.ron",
            "pipelines/fused.ron",
        ],
    );
    // Each shot's face is acquired on the cut's own frame (the first one `init`).
    let acquired: Vec<u64> = rows
        .iter()
        .filter(|r| matches!(r.status, Status::Init | Status::Reacquired))
        .map(|r| r.frame)
        .collect();
    for cut in [1, 98, 154, 200] {
        assert!(
            acquired.contains(&cut),
            "cut {cut}: acquisitions {acquired:?}"
        );
    }
}

#[test]
fn a_stage_killed_after_a_reacquisition_takes_over_exactly() {
    let input = clip("Megamind.avi");
    let d = tmp("greacq-kill");
    let want = track(&input, &d.join("track"));
    // After the cut at frame 98 (reference-update trained tracker 2 on frame 98 or
    // just after) and before the next at 154.
    const KILL_AT: usize = 120;
    assert!(want[..KILL_AT]
        .iter()
        .any(|r| r.frame >= 98 && r.status == Status::Reacquired));
    for stage in ["reference-update", "pose-cca", "patch-warp"] {
        let out = d.join(format!("kill-{stage}"));
        let mut cmd = bin();
        cmd.arg("run")
            .arg(root().join("pipelines/paper.ron"))
            .arg("--input")
            .arg(&input)
            .arg("--out")
            .arg(&out)
            .args(["--set", "sink.overlay=false"])
            .current_dir(root());
        let live = start_run(&mut cmd);
        let states = out.join("states.csv");
        let t = Instant::now();
        while rows_written(&states) < KILL_AT {
            assert!(t.elapsed() < Duration::from_secs(120), "no progress");
            std::thread::sleep(Duration::from_millis(2));
        }
        let pid = stage_pid(live.run, stage).unwrap_or_else(|| panic!("no process for {stage}"));
        let at = rows_written(&states);
        // SAFETY: kill(2) on a pid we just found; no memory is involved.
        assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0);
        let (status, stderr) = live.finish();
        assert!(status.success(), "{stage}: the run failed:\n{stderr}");
        assert!(
            stderr.contains(&format!("stage `{stage}` failed (signal: 9 (SIGKILL))")),
            "{stage}: the restart is logged:\n{stderr}"
        );
        let got = read_states(&states).unwrap();
        assert_rows(&format!("{stage} killed at row {at}"), &got, &want, 1e-3);
        eprintln!("{stage}: SIGKILL at row {at}, all 270 rows as `facetrack track`");
    }
}
