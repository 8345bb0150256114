//! The `sink` stage: writes every final state to states.csv (the rows of `facetrack
//! track`), optionally states.jsonl and overlay.mp4, and passes each one on (to the
//! capture's `done`, and to custom subscribers). Written once on the stage runtime
//! ([`super::stage::Stage`]): a process `facetrack-sink` over iceoryx2, or a thread of
//! `facetrack run --in-process`.
//!
//! - [`Sink`] is the writer (plain, no transport): [`Sink::on_final`] writes a row,
//!   [`Sink::draw`] a frame of the overlay, [`Sink::resume`] continues the files of a
//!   killed process after their last whole row.
//! - [`SinkStage`] is the stage: it pairs each final state with its frame by frame number
//!   (when the overlay is on, a copy of each frame waits for its final state, or the
//!   final state for its frame — the two inputs arrive in either order), writes them in
//!   frame order, stamps [`LINEAGE_SINK`], records the capture-to-sink latency and sends
//!   the state on. A final state of a frame already written (sent again by a peer after a
//!   restart) is passed on again and not written twice; a restarted process resumes the
//!   files and, with an overlay, draws the frames written before it again from the input.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crossbeam_channel::Sender;
use serde::Deserialize;

use super::messages::{monotonic_ns, FinalStateMsg, LINEAGE_CAPTURE, LINEAGE_SINK};
use super::stage::{Inbound, Message, Outputs, Stage, StageContext};
use super::stages::{Acquisitions, FrameInput, FrameRef, StageError};
use crate::app::row;
use crate::frame::FrameView;
use crate::graph::catalogue::{self, KindSpec};
use crate::io::states_csv::StatesWriter;
use crate::model::FaceModel;
use crate::track::correct::Subject;
use crate::track::Tracker;
use crate::video::VideoReader;

/// Where and how the sink writes its overlay: path, fps, the mesh's triangles, and the
/// writer once the first frame gave its size.
#[derive(Debug)]
struct OverlayPlan {
    path: PathBuf,
    fps: f64,
    faces: Vec<[usize; 3]>,
    writer: Option<crate::video::overlay::Overlay>,
}

impl OverlayPlan {
    /// The overlay writer, created at the size of the first frame drawn.
    fn writer_for(
        &mut self,
        view: &FrameView<'_>,
    ) -> Result<&mut crate::video::overlay::Overlay, StageError> {
        if self.writer.is_none() {
            self.writer = Some(crate::video::overlay::Overlay::create(
                &self.path,
                self.fps,
                view.width(),
                view.height(),
                &self.faces,
            )?);
        }
        self.writer
            .as_mut()
            .ok_or_else(|| StageError::Protocol("the overlay writer was not created".into()))
    }
}

/// An I/O error on `path`.
fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> StageError + '_ {
    move |source| StageError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The vertices of final state `m`: projected again in f64 by `projector` when there is
/// one, with the shape units of the message (the drift correction's learned shape, kept
/// in `learned` while it stays the same) where they are not the tracker's, so the rows
/// match `facetrack track`'s exactly; else the message's f32 ones.
fn vertices_of(
    projector: &mut Option<Tracker>,
    learned: &mut Option<Subject>,
    m: &FinalStateMsg,
) -> Vec<[f64; 2]> {
    match projector.as_mut() {
        Some(t) => {
            let su = &m.shape_units;
            if !(su.iter().all(|v| v.is_finite()) && su.as_slice() != t.shape_units()) {
                return t.project_vertices(&m.state.b);
            }
            if learned
                .as_ref()
                .is_none_or(|s| s.shape_units() != su.as_slice())
            {
                *learned = Some(Subject::new(t.model(), su, *t.camera()));
            }
            match learned {
                Some(s) => s.project(&m.state.b),
                None => t.project_vertices(&m.state.b),
            }
        }
        None => m
            .vertices
            .iter()
            .map(|v| [v[0] as f64, v[1] as f64])
            .collect(),
    }
}

/// The sink: writes states.csv (the rows of `facetrack track`), optionally
/// states.jsonl, and hands each final state back for republishing.
pub struct Sink {
    writer: StatesWriter<BufWriter<File>>,
    overlay: Option<OverlayPlan>,
    jsonl: Option<(PathBuf, BufWriter<File>)>,
    projector: Option<Tracker>,
    /// The person with the last learned shape a message carried ([`vertices_of`]).
    learned: Option<Subject>,
    path: PathBuf,
    rows: u64,
    next_seq: u64,
    /// Flush every row at once (a restartable sink: states.csv is its checkpoint).
    durable: bool,
    /// Rows found in states.csv by [`Sink::resume`], to draw again into a new overlay.
    resumed: Vec<crate::io::states_csv::StateRow>,
    /// Where the projectors of later epochs come from, and the model to fetch them with.
    follow: Option<(Arc<dyn Acquisitions>, FaceModel)>,
    /// The epoch of `projector`.
    epoch: u32,
}

impl std::fmt::Debug for Sink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sink")
            .field("path", &self.path)
            .field("rows", &self.rows)
            .finish_non_exhaustive()
    }
}

impl Sink {
    /// Creates `out/states.csv` (and `out/states.jsonl`). With a `projector` (a tracker
    /// of the same person) the vertex columns are projected again in f64 from the state,
    /// so the rows are byte-identical to `facetrack track`'s; without one they come from
    /// the message's f32 vertices.
    pub fn create(out: &Path, jsonl: bool, projector: Option<Tracker>) -> Result<Self, StageError> {
        std::fs::create_dir_all(out).map_err(io_err(out))?;
        let path = out.join("states.csv");
        let writer = StatesWriter::create(&path)?;
        let jsonl = if jsonl {
            let p = out.join("states.jsonl");
            let f = File::create(&p).map_err(io_err(&p))?;
            Some((p, BufWriter::new(f)))
        } else {
            None
        };
        Ok(Self::over(
            writer,
            jsonl,
            path,
            projector,
            Vec::new(),
            false,
        ))
    }

    /// A sink over its open files, after the rows of `resumed` (empty for a new one).
    fn over(
        writer: StatesWriter<BufWriter<File>>,
        jsonl: Option<(PathBuf, BufWriter<File>)>,
        path: PathBuf,
        projector: Option<Tracker>,
        resumed: Vec<crate::io::states_csv::StateRow>,
        durable: bool,
    ) -> Self {
        let n = resumed.len() as u64;
        Self {
            writer,
            jsonl,
            overlay: None,
            projector,
            learned: None,
            path,
            rows: n,
            next_seq: n,
            durable,
            resumed,
            follow: None,
            epoch: 0,
        }
    }

    /// A restarted sink: continues `out/states.csv` after its last whole row (a line
    /// cut by the kill is dropped), and states.jsonl after as many lines. Rows are then
    /// written through at once ([`Sink::durable`]).
    pub fn resume(out: &Path, jsonl: bool, projector: Option<Tracker>) -> Result<Self, StageError> {
        let path = out.join("states.csv");
        let (writer, rows) = StatesWriter::resume(&path)?;
        let jsonl = if jsonl {
            let p = out.join("states.jsonl");
            let text = std::fs::read(&p).unwrap_or_default();
            // Keep as many whole lines as states.csv has rows (the JSON line of a frame is
            // written first, so there may be one more).
            let mut end = 0;
            for _ in 0..rows.len() {
                match text[end..].iter().position(|&b| b == b'\n') {
                    Some(i) => end += i + 1,
                    None => break,
                }
            }
            let f = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&p)
                .and_then(|f| f.set_len(end as u64).map(|_| f))
                .map_err(io_err(&p))?;
            Some((p, BufWriter::new(f)))
        } else {
            None
        };
        Ok(Self::over(writer, jsonl, path, projector, rows, true))
    }

    /// Projects the states of later epochs (re-acquired faces) with their trackers,
    /// fetched from `acquisitions` with `model`, so that the vertex columns stay those of
    /// `facetrack track`.
    pub fn with_acquisitions(
        mut self,
        acquisitions: Arc<dyn Acquisitions>,
        model: FaceModel,
    ) -> Self {
        self.follow = Some((acquisitions, model));
        self
    }

    /// The vertices of `m` ([`vertices_of`]), with the projector of its epoch.
    fn vertices(&mut self, m: &FinalStateMsg) -> Result<Vec<[f64; 2]>, StageError> {
        let epoch = m.state.epoch;
        if let Some((acq, model)) = &self.follow {
            if epoch != self.epoch || (self.projector.is_none() && epoch > 0) {
                self.projector = Some(acq.fetch(model, epoch)?);
                self.epoch = epoch;
            }
        }
        Ok(vertices_of(&mut self.projector, &mut self.learned, m))
    }

    /// Projects the vertex columns with `projector` (`vertices_of`).
    pub fn with_projector(mut self, projector: Option<Tracker>) -> Self {
        self.projector = projector;
        self
    }

    /// Writes every row through at once (for a sink that may be restarted).
    pub fn durable(mut self, on: bool) -> Self {
        self.durable = on;
        self
    }

    /// The frame whose final state comes next.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// After [`Sink::resume`] with an overlay: draws the rows already written again, on
    /// the frames of `input` decoded anew, so that the overlay has every frame. Returns
    /// the frames drawn (0 for a camera, whose frames are gone: the overlay then starts
    /// at the restart, and the caller says so).
    pub fn redraw(&mut self, input: &Path) -> Result<u64, StageError> {
        let rows = std::mem::take(&mut self.resumed);
        let Some(plan) = self.overlay.as_mut() else {
            return Ok(0);
        };
        if rows.is_empty() || crate::video::camera_index(&input.display().to_string()).is_some() {
            return Ok(0);
        }
        let mut reader = VideoReader::open(input)?;
        let mut drawn = 0;
        for r in &rows {
            let Some(frame) = reader.read_gray()? else {
                break;
            };
            let view = frame.view().map_err(|e| {
                StageError::Protocol(format!("{}: frame {}: {e}", input.display(), r.frame))
            })?;
            plan.writer_for(&view)?
                .write(&view, &r.vertices, r.status, r.frame)?;
            drawn += 1;
        }
        Ok(drawn)
    }

    /// Also writes `out/overlay.mp4` at `fps`, the mesh of `faces` drawn on the frames
    /// given to [`Sink::draw`].
    pub fn with_overlay(mut self, fps: f64, faces: &[[usize; 3]]) -> Self {
        let dir = self
            .path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default();
        self.overlay = Some(OverlayPlan {
            path: dir.join("overlay.mp4"),
            fps,
            faces: faces.to_vec(),
            writer: None,
        });
        self
    }

    /// Whether an overlay is being written.
    pub fn has_overlay(&self) -> bool {
        self.overlay.is_some()
    }

    /// The overlay's path, if one is written.
    pub fn overlay_path(&self) -> Option<&Path> {
        self.overlay.as_ref().map(|p| p.path.as_path())
    }

    /// Draws final state `m` on its `frame` into the overlay (a no-op without one).
    pub fn draw(&mut self, m: &FinalStateMsg, frame: &impl FrameInput) -> Result<(), StageError> {
        if self.overlay.is_none() {
            return Ok(());
        }
        let s = &m.state;
        let view = frame.view_for(s.seq, || format!("overlay: final state {}", s.seq))?;
        let pts = self.vertices(m)?;
        let plan = self.overlay.as_mut().expect("checked above");
        plan.writer_for(&view)?
            .write(&view, &pts, s.status()?, s.seq)?;
        Ok(())
    }

    /// Writes one final state (they must come in frame order, from 0).
    pub fn on_final(&mut self, m: &FinalStateMsg) -> Result<(), StageError> {
        let s = &m.state;
        let status = s.status()?;
        if s.seq != self.next_seq {
            return Err(StageError::Protocol(format!(
                "final state of frame {} when frame {} was expected",
                s.seq, self.next_seq
            )));
        }
        let pts = self.vertices(m)?;
        // The JSON line first: a resumed sink keeps as many JSON lines as CSV rows.
        if let Some((p, w)) = self.jsonl.as_mut() {
            let line = serde_json::json!({
                "frame": s.seq,
                "status": status.as_str(),
                "b": s.b.to_vec(),
                "residuals": s.residuals.to_vec(),
                "lineage_ns": s.lineage.to_vec(),
            });
            writeln!(w, "{line}").map_err(io_err(p))?;
        }
        self.writer
            .write(&row(s.seq, status, &s.b, &s.residuals, &pts))?;
        if self.durable {
            if let Some((p, w)) = self.jsonl.as_mut() {
                w.flush().map_err(io_err(p))?;
            }
            self.writer.flush()?;
        }
        self.rows += 1;
        self.next_seq += 1;
        Ok(())
    }

    /// Rows written.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Flushes the files; returns the path of states.csv.
    pub fn finish(mut self) -> Result<PathBuf, StageError> {
        self.writer.flush()?;
        if let Some(o) = self.overlay.take().and_then(|p| p.writer) {
            o.finish()?;
        }
        if let Some((p, w)) = self.jsonl.as_mut() {
            w.flush().map_err(io_err(p))?;
        }
        Ok(self.path)
    }
}

/// The parameters of a `sink` stage (the kind's spec in [`catalogue::KINDS`]).
#[derive(Debug, Clone, Deserialize)]
pub struct SinkParams {
    /// The output folder (created).
    pub out: PathBuf,
    /// Also write states.jsonl.
    #[serde(default)]
    pub jsonl: bool,
    /// Also write overlay.mp4 (needs `frames` linked).
    #[serde(default)]
    pub overlay: bool,
}

/// The `sink` stage (module documentation).
pub struct SinkStage {
    /// `None` once finished.
    sink: Option<Sink>,
    /// Whether frames are drawn (`overlay`); without it linked frames are dropped.
    overlay: bool,
    /// The overlay's frame rate (the capture's input's).
    fps: f64,
    /// Copies of the frames whose final state has not come yet (overlay only).
    frames: BTreeMap<u64, FrameRef>,
    /// Final states waiting for their frame (overlay only), or for an earlier one.
    finals: BTreeMap<u64, FinalStateMsg>,
    /// Also gets every final state written (in process: [`super::RunOptions`]).
    subscriber: Option<Sender<FinalStateMsg>>,
    /// The states.csv path and the rows written, once finished.
    written: Option<PathBuf>,
    rows: u64,
}

impl std::fmt::Debug for SinkStage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SinkStage")
            .field("sink", &self.sink)
            .field("frames_waiting", &self.frames.len())
            .field("finals_waiting", &self.finals.len())
            .finish_non_exhaustive()
    }
}

impl SinkStage {
    /// In process: projects the vertex columns again in f64 with `projector` (the
    /// tracker of the person; later epochs' from `acquisitions`, with `model`), so that
    /// states.csv is byte-identical to `facetrack track`'s, and draws `model`'s mesh.
    /// Between processes the vertex columns are the message's f32 ones.
    pub fn with_projector(
        mut self,
        projector: Option<Tracker>,
        acquisitions: Arc<dyn Acquisitions>,
        model: FaceModel,
    ) -> Self {
        if let Some(sink) = self.sink.take() {
            let mut sink = sink.with_projector(projector);
            if self.overlay {
                sink = sink.with_overlay(self.fps, model.faces());
            }
            self.sink = Some(sink.with_acquisitions(acquisitions, model));
        }
        self
    }

    /// Also sends every final state written to `subscriber` (a receiver that went away
    /// is ignored).
    pub fn with_subscriber(mut self, subscriber: Option<Sender<FinalStateMsg>>) -> Self {
        self.subscriber = subscriber;
        self
    }

    /// Where states.csv is written.
    pub fn states_csv(&self) -> Option<&Path> {
        self.written
            .as_deref()
            .or_else(|| self.sink.as_ref().map(|s| s.path.as_path()))
    }

    fn sink(&mut self) -> Result<&mut Sink, StageError> {
        self.sink
            .as_mut()
            .ok_or_else(|| StageError::Protocol("a message after the sink finished".into()))
    }

    /// Writes the final states that can be written now, in frame order, and sends them on.
    fn write_ready(&mut self, out: &mut Outputs<'_>) -> Result<(), StageError> {
        loop {
            let next = self.sink()?.next_seq();
            let Some(m) = self.finals.get(&next) else {
                return Ok(());
            };
            let mut m = *m;
            if self.overlay {
                let Some(frame) = self.frames.get(&next) else {
                    return Ok(());
                };
                let frame = frame.clone();
                self.sink()?.draw(&m, &frame)?;
            }
            self.sink()?.on_final(&m)?;
            self.finals.remove(&next);
            self.frames = self.frames.split_off(&(next + 1));
            m.state.lineage[LINEAGE_SINK] = monotonic_ns();
            let captured = m.state.lineage[LINEAGE_CAPTURE];
            if captured > 0 && m.state.seq > 0 {
                out.record_end_to_end(m.state.lineage[LINEAGE_SINK].saturating_sub(captured));
            }
            if let Some(s) = &self.subscriber {
                let _ = s.send(m);
            }
            out.send_final("final", &m)?;
        }
    }
}

impl Stage for SinkStage {
    type Params = SinkParams;

    fn spec() -> &'static KindSpec {
        catalogue::kind("sink").expect("a built-in kind")
    }

    fn new(p: SinkParams, ctx: &StageContext) -> Result<Self, StageError> {
        let frames_linked = ctx.is_linked("frames");
        if p.overlay && !frames_linked {
            return Err(StageError::Protocol(format!(
                "`overlay: true` needs the frames: add the link (\"capture.frames\", \"{}.frames\")",
                ctx.name
            )));
        }
        let capture = ctx.graph.stages.iter().find(|s| s.kind_name() == "capture");
        let input = capture
            .and_then(|s| s.params.get("input"))
            .and_then(|v| v.as_str());
        // A restarted process continues the states.csv of the one before.
        let mut sink = if ctx.restart > 0 {
            let s = Sink::resume(&p.out, p.jsonl, None)?;
            println!("resuming states.csv after {} rows", s.rows());
            s
        } else {
            Sink::create(&p.out, p.jsonl, None)?.durable(ctx.restartable)
        };
        let fps = if p.overlay {
            capture_fps(&ctx.graph)
        } else {
            25.0
        };
        if p.overlay {
            let model = FaceModel::load_default(None)?;
            sink = sink.with_overlay(fps, model.faces());
            if ctx.restart > 0 {
                let input = input.unwrap_or("the video");
                let n = sink.redraw(Path::new(input))?;
                if n < sink.rows() {
                    eprintln!(
                        "warning: overlay: frames 0..{} could not be drawn again (the input \
                         {input} cannot be read again): the overlay starts at frame {}",
                        sink.rows(),
                        sink.rows()
                    );
                } else {
                    println!("overlay: drew the {n} frames written before the restart again");
                }
            }
        }
        Ok(Self {
            sink: Some(sink),
            overlay: p.overlay,
            fps,
            frames: BTreeMap::new(),
            finals: BTreeMap::new(),
            subscriber: None,
            written: None,
            rows: 0,
        })
    }

    fn on_message(&mut self, m: Inbound<'_>, out: &mut Outputs<'_>) -> Result<(), StageError> {
        let next = self.sink()?.next_seq();
        match m.message {
            Message::Frame(f) => {
                let h = *f.frame_header();
                // Without an overlay, and for frames written already, nothing to keep.
                if self.overlay && h.seq >= next {
                    let copy = f.checked_view()?.to_owned_frame();
                    self.frames
                        .insert(h.seq, FrameRef::new(h.run_id, h.seq, h.t_capture_ns, copy));
                }
            }
            Message::Final(f) if f.state.seq < next => {
                // Written already (sent again after a restart): passed on once more, the
                // capture may not have had it.
                return out.send_final("final", f);
            }
            Message::Final(f) => {
                self.finals.insert(f.state.seq, *f);
            }
            other => return Err(StageError::Protocol(format!("{other:?} on `{}`", m.port))),
        }
        self.write_ready(out)
    }

    /// Without an overlay the frames are only drained: they need not wake the process.
    fn wakes_on(&self, port: &str) -> bool {
        self.overlay || port != "frames"
    }

    fn frames_done(&self) -> Option<u64> {
        Some(self.sink.as_ref().map_or(self.rows, Sink::rows))
    }

    fn finish(&mut self) -> Result<(), StageError> {
        let Some(sink) = self.sink.take() else {
            return Ok(());
        };
        let rows = sink.rows();
        let waiting = self.finals.keys().next().copied();
        self.written = Some(sink.finish()?);
        self.rows = rows;
        match waiting {
            None => Ok(()),
            Some(seq) => Err(StageError::Protocol(format!(
                "the run ended with the final state of frame {seq} unwritten (the final state \
                 of frame {rows} never came{})",
                if self.overlay { ", or its frame" } else { "" }
            ))),
        }
    }
}

/// The frame rate of the capture's input (25 when the file does not say).
fn capture_fps(graph: &crate::graph::ValidGraph) -> f64 {
    graph
        .stages
        .iter()
        .find(|s| s.kind_name() == "capture")
        .and_then(|s| s.params.get("input"))
        .and_then(|v| v.as_str())
        .and_then(|p| crate::video::VideoReader::open(Path::new(p)).ok())
        .map(|r| r.info().fps)
        .filter(|f| f.is_finite() && *f > 0.0)
        .unwrap_or(25.0)
}

#[cfg(test)]
mod tests {
    use super::super::messages::StateMsg;
    use super::*;
    use crate::model::N_VERTICES;

    #[test]
    fn a_resumed_sink_continues_both_files_after_their_last_whole_row() {
        let out = std::env::temp_dir().join(format!("ft-sink-resume-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let fin = |seq: u64| FinalStateMsg {
            state: StateMsg::new(9, seq, [0.1 * seq as f64; crate::model::N_STATE]),
            vertices: [[1.0, 2.0]; N_VERTICES],
            shape_units: [0.0; crate::pipeline::messages::N_SHAPE_UNITS],
        };
        let mut sink = Sink::create(&out, true, None).unwrap().durable(true);
        for seq in 0..3 {
            sink.on_final(&fin(seq)).unwrap();
        }
        // Killed while writing frame 3: its JSON line is whole, its CSV row cut.
        {
            let mut j = std::fs::OpenOptions::new()
                .append(true)
                .open(out.join("states.jsonl"))
                .unwrap();
            writeln!(j, "{{\"frame\": 3}}").unwrap();
            let mut c = std::fs::OpenOptions::new()
                .append(true)
                .open(out.join("states.csv"))
                .unwrap();
            write!(c, "3,tracked,0.3").unwrap();
        }
        drop(sink);
        let mut sink = Sink::resume(&out, true, None).unwrap();
        assert_eq!((sink.rows(), sink.next_seq()), (3, 3));
        assert!(sink.on_final(&fin(4)).is_err(), "frame 3 comes next");
        sink.on_final(&fin(3)).unwrap();
        sink.finish().unwrap();
        let rows = crate::io::states_csv::read_states(&out.join("states.csv")).unwrap();
        assert_eq!(
            rows.iter().map(|r| r.frame).collect::<Vec<_>>(),
            [0, 1, 2, 3]
        );
        let jsonl = std::fs::read_to_string(out.join("states.jsonl")).unwrap();
        let frames: Vec<u64> = jsonl
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["frame"]
                    .as_u64()
                    .unwrap()
            })
            .collect();
        assert_eq!(frames, [0, 1, 2, 3]);
        std::fs::remove_dir_all(out).unwrap();
    }

    /// What a stage sends, as a transport would carry it.
    #[derive(Default)]
    struct Sent {
        finals: Vec<u64>,
        /// Whether each had the sink's lineage stamp.
        stamped: Vec<bool>,
        e2e: usize,
    }

    impl super::super::stage::Emit for Sent {
        fn emit(
            &mut self,
            port: &'static str,
            msg: super::super::stage::Outbound,
        ) -> Result<(), StageError> {
            assert_eq!(port, "final");
            match msg {
                super::super::stage::Outbound::Final(f) => {
                    self.finals.push(f.state.seq);
                    self.stamped.push(f.state.lineage[LINEAGE_SINK] > 0);
                }
                other => panic!("{other:?}"),
            }
            Ok(())
        }

        fn end_to_end(&mut self, _ns: u64) {
            self.e2e += 1;
        }
    }

    fn final_of(seq: u64) -> FinalStateMsg {
        let mut state = StateMsg::new(9, seq, [0.01 * seq as f64; crate::model::N_STATE]);
        state.lineage[LINEAGE_CAPTURE] = 1;
        FinalStateMsg {
            state,
            vertices: [[10.0, 12.0]; N_VERTICES],
            shape_units: [0.0; crate::pipeline::messages::N_SHAPE_UNITS],
        }
    }

    fn frame_of(seq: u64) -> FrameRef {
        let f = crate::frame::Frame::filled(64, 48, crate::frame::PixelFormat::Gray8, seq as u8);
        FrameRef::new(9, seq, 1, f)
    }

    /// A sink stage of the default graph writing to `out`, with or without the overlay.
    fn stage_in(out: &Path, overlay: bool) -> SinkStage {
        let sets = [
            "capture.input=/nonexistent/clip.mp4".to_string(),
            format!("sink.out={}", out.display()),
            format!("sink.overlay={overlay}"),
        ];
        let g = crate::graph::parse_with_overrides(
            include_str!("../../pipeline.ron"),
            "pipeline.ron",
            &sets,
        )
        .unwrap();
        let s = g.stage("sink").unwrap().clone();
        let ctx = StageContext::of(&g, &s, 9, 0, false);
        let p: SinkParams = super::super::stage::params_of(&s).unwrap();
        <SinkStage as Stage>::new(p, &ctx).unwrap()
    }

    /// A sink stage writing to a fresh folder `tag`, and what it sends.
    fn fresh(tag: &str, overlay: bool) -> (PathBuf, SinkStage, Sent) {
        let out = std::env::temp_dir().join(format!("ft-sink-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let stage = stage_in(&out, overlay);
        (out, stage, Sent::default())
    }

    fn give(stage: &mut SinkStage, sent: &mut Sent, port: &'static str, m: Message<'_>) {
        let mut out = Outputs::new(SinkStage::spec(), sent);
        stage
            .on_message(Inbound { port, message: m }, &mut out)
            .unwrap();
    }

    /// Gives frame `seq`.
    fn frame(stage: &mut SinkStage, sent: &mut Sent, seq: u64) {
        give(stage, sent, "frames", Message::Frame(&frame_of(seq)));
    }

    /// Gives the final state of frame `seq`.
    fn fin(stage: &mut SinkStage, sent: &mut Sent, seq: u64) {
        give(stage, sent, "final", Message::Final(&final_of(seq)));
    }

    #[test]
    fn the_stage_pairs_frames_and_final_states_in_either_order_and_writes_in_frame_order() {
        let (out, mut stage, mut sent) = fresh("pairs", true);
        assert!(
            Stage::wakes_on(&stage, "frames"),
            "an overlay needs each frame"
        );
        // Frame 0 first, then its final state: written at the final state.
        frame(&mut stage, &mut sent, 0);
        assert!(sent.finals.is_empty());
        fin(&mut stage, &mut sent, 0);
        assert_eq!(sent.finals, [0]);
        // Final state 1 before its frame: it waits for it.
        fin(&mut stage, &mut sent, 1);
        assert_eq!(sent.finals, [0]);
        frame(&mut stage, &mut sent, 1);
        assert_eq!(sent.finals, [0, 1]);
        // Frames 2 and 3 ahead of their final states.
        frame(&mut stage, &mut sent, 2);
        frame(&mut stage, &mut sent, 3);
        fin(&mut stage, &mut sent, 2);
        fin(&mut stage, &mut sent, 3);
        assert_eq!(sent.finals, [0, 1, 2, 3]);
        // A final state written already (a peer sent it again after a restart): passed on
        // again, not written again.
        fin(&mut stage, &mut sent, 1);
        assert_eq!(sent.finals, [0, 1, 2, 3, 1]);
        assert_eq!(sent.stamped, [true, true, true, true, false]);
        assert_eq!(sent.e2e, 3, "frames 1..=3 (frame 0 is the training frame)");
        assert_eq!(Stage::frames_done(&stage), Some(4));
        Stage::finish(&mut stage).unwrap();
        let rows = crate::io::states_csv::read_states(&out.join("states.csv")).unwrap();
        assert_eq!(
            rows.iter().map(|r| r.frame).collect::<Vec<_>>(),
            [0, 1, 2, 3]
        );
        let mut r = VideoReader::open(&out.join("overlay.mp4")).unwrap();
        let mut n = 0;
        while r.read_gray().unwrap().is_some() {
            n += 1;
        }
        assert_eq!(n, 4, "one overlay frame per row");
        std::fs::remove_dir_all(out).unwrap();
    }

    #[test]
    fn without_an_overlay_frames_are_dropped_and_a_run_ending_early_is_an_error() {
        let (out, mut stage, mut sent) = fresh("plain", false);
        // The frames are only drained: between processes they do not wake the sink.
        assert!(!Stage::wakes_on(&stage, "frames") && Stage::wakes_on(&stage, "final"));
        frame(&mut stage, &mut sent, 0);
        fin(&mut stage, &mut sent, 0);
        assert_eq!(sent.finals, [0], "written without waiting for a frame");
        frame(&mut stage, &mut sent, 1);
        assert!(stage.frames.is_empty(), "no copy without an overlay");
        // Frame 2's final state before frame 1's: it waits, and the run ending then is an
        // error naming both.
        fin(&mut stage, &mut sent, 2);
        assert_eq!(sent.finals, [0]);
        let e = Stage::finish(&mut stage).unwrap_err().to_string();
        assert!(
            e.contains("frame 2") && e.contains("final state of frame 1 never came"),
            "{e}"
        );
        assert!(!out.join("overlay.mp4").exists());
        std::fs::remove_dir_all(out).unwrap();
    }

    #[test]
    fn an_overlay_without_frames_linked_is_refused_naming_the_link() {
        let g = crate::graph::parse_with_overrides(
            &include_str!("../../pipeline.ron")
                .replace("(\"capture.frames\", \"sink.frames\"),", ""),
            "pipeline.ron",
            &["sink.overlay=true"],
        )
        .unwrap();
        let s = g.stage("sink").unwrap().clone();
        let ctx = StageContext::of(&g, &s, 9, 0, false);
        let p: SinkParams = super::super::stage::params_of(&s).unwrap();
        let e = <SinkStage as Stage>::new(p, &ctx).unwrap_err().to_string();
        assert!(e.contains("(\"capture.frames\", \"sink.frames\")"), "{e}");
    }
}
