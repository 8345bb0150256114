//! The run's reports: the stages' profiles gathered into a [`RunProfile`], written as
//! `report.json`, a Chrome trace `trace.json` and the printed table.

use super::*;

/// The whole run: every stage's profile and the run's totals.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunProfile {
    /// The stages' profiles, in graph order.
    pub stages: Vec<StageProfile>,
    /// Frames of the run (the rows the sink wrote).
    pub frames: u64,
    /// Wall time of the run, s.
    pub wall_s: f64,
    /// The transport (`"ipc"`, `"in-process"`, …).
    pub transport: String,
    /// The graph (its file or name).
    pub graph: String,
    /// The stages restarted during the run, in order.
    #[serde(default)]
    pub restarts: Vec<RestartRecord>,
}

/// One restart of a stage (a crash, a non-zero exit or a kill), as the launcher saw it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RestartRecord {
    /// The stage.
    pub stage: String,
    /// Its restart count after this one (1 for the first).
    pub restart: u32,
    /// How the dead process ended (exit status or signal).
    pub status: String,
    /// The last line it wrote on stderr.
    pub last_error: String,
    /// The first frame the sink had not written when it was restarted.
    pub frame: u64,
    /// When, seconds from the start of the run.
    pub at_s: f64,
}

/// `a / b`, 0 when `b` is not positive or the result is not finite.
fn ratio(a: f64, b: f64) -> f64 {
    let r = a / b;
    if b > 0.0 && r.is_finite() {
        r
    } else {
        0.0
    }
}

/// One complete (`"X"`) or metadata (`"M"`) trace event.
#[derive(Serialize)]
struct TraceEvent<'a> {
    name: &'a str,
    ph: &'static str,
    pid: u32,
    tid: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    ts: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    dur: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    cat: Option<&'a str>,
    args: TraceArgs<'a>,
}

#[derive(Serialize)]
#[serde(untagged)]
enum TraceArgs<'a> {
    Seq { seq: u64 },
    Name { name: String },
    Sort { sort_index: usize },
    Label { name: &'a str },
}

#[derive(Serialize)]
struct Trace<'a> {
    #[serde(rename = "traceEvents")]
    trace_events: Vec<TraceEvent<'a>>,
    #[serde(rename = "displayTimeUnit")]
    display_time_unit: &'static str,
}

impl RunProfile {
    /// Messages received per frame: the sum of every stage's `received` over `frames`
    /// (0 without frames).
    pub fn hops_per_frame(&self) -> f64 {
        let received: u64 = self.stages.iter().map(|s| s.received).sum();
        ratio(received as f64, self.frames as f64)
    }

    /// Frames per second: `frames / wall_s` (0 without wall time).
    pub fn fps(&self) -> f64 {
        ratio(self.frames as f64, self.wall_s)
    }

    /// The end-to-end latency: that of the first stage that has one (the sink).
    pub fn e2e(&self) -> Option<&Summary> {
        self.stages.iter().find_map(|s| s.e2e_us.as_ref())
    }

    /// The end-to-end latency of the frames captured after the first row was written
    /// ([`StageProfile::e2e_steady_us`]): that of the first stage that has one.
    pub fn e2e_steady(&self) -> Option<&Summary> {
        self.stages.iter().find_map(|s| s.e2e_steady_us.as_ref())
    }

    /// The run's steady rate, frames per second: the sink's rows from frame 2's to the
    /// last, over the time between them ([`StageProfile::e2e_second_ns`]). Unlike
    /// [`RunProfile::fps`] (the run's wall time, start-up included), it leaves out frame
    /// 0's start-up, as a tracker's loop over frames 1.. does; 0 with fewer than three rows.
    pub fn steady_fps(&self) -> f64 {
        let Some(s) = self.stages.iter().find(|s| s.e2e_us.is_some()) else {
            return 0.0;
        };
        let rows = s.e2e_us.as_ref().map_or(0, |e| e.count);
        if rows < 3 || s.e2e_last_ns <= s.e2e_second_ns || s.e2e_second_ns == 0 {
            return 0.0;
        }
        (rows - 2) as f64 / ((s.e2e_last_ns - s.e2e_second_ns) as f64 / 1e9)
    }

    /// The start-up, ms: from the capture's first frame to the sink's row of frame 2
    /// (frame 0's training and the chain's first frames); `None` without a capture or
    /// two rows. In one process the CCA stages train before the threads start, so it
    /// leaves that out there (`RunReport::train_s`).
    pub fn startup_ms(&self) -> Option<f64> {
        let first = self
            .stages
            .iter()
            .find(|s| s.kind == "capture")
            .map(|s| s.first_ns)
            .filter(|t| *t > 0)?;
        let second = self
            .stages
            .iter()
            .find(|s| s.e2e_us.is_some())
            .map(|s| s.e2e_second_ns)
            .filter(|t| *t > first)?;
        Some((second - first) as f64 / 1e6)
    }

    /// `report.json`: `frames`, `wall_s`, `fps`, `steady_fps` ([`RunProfile::steady_fps`]),
    /// `startup_ms` (or `null`), `hops_per_frame`, `transport`, `graph`,
    /// `end_to_end_us` (`{count, mean, p50, p99, max}` or `null`), `end_to_end_steady_us`
    /// (the same over the frames captured after the first row: [`RunProfile::e2e_steady`]), per stage
    /// `{stage, kind, pid, count, received, frames, service_us: {mean, p50, p90, p99, max},
    /// wait_us: {p50, p99}, cpu_pct (null if unknown), events_dropped}` and per link
    /// `{link, stage (the receiver), count, p50_us, p99_us}`.
    pub fn report_json(&self) -> Value {
        let stages: Vec<Value> = self
            .stages
            .iter()
            .map(|s| {
                json!({
                    "stage": s.stage,
                    "kind": s.kind,
                    "pid": s.pid,
                    "count": s.count,
                    "received": s.received,
                    "frames": s.frames,
                    "health": s.health,
                    "service_us": {
                        "mean": s.service_us.mean,
                        "p50": s.service_us.p50,
                        "p90": s.service_us.p90,
                        "p99": s.service_us.p99,
                        "max": s.service_us.max,
                    },
                    "wait_us": { "p50": s.wait_us.p50, "p99": s.wait_us.p99 },
                    "cpu_pct": s.cpu_pct(),
                    "events_dropped": s.events_dropped,
                })
            })
            .collect();
        let links: Vec<Value> = self
            .stages
            .iter()
            .flat_map(|s| {
                s.hops.iter().map(move |h| {
                    json!({
                        "link": h.link,
                        "stage": s.stage,
                        "count": h.latency_us.count,
                        "p50_us": h.latency_us.p50,
                        "p99_us": h.latency_us.p99,
                    })
                })
            })
            .collect();
        let latency = |e: &Summary| json!({ "count": e.count, "mean": e.mean, "p50": e.p50, "p99": e.p99, "max": e.max });
        let e2e = self.e2e().map(latency);
        let e2e_steady = self.e2e_steady().map(latency);
        json!({
            "frames": self.frames,
            "wall_s": self.wall_s,
            "fps": self.fps(),
            "steady_fps": self.steady_fps(),
            "startup_ms": self.startup_ms(),
            "hops_per_frame": self.hops_per_frame(),
            "transport": self.transport,
            "graph": self.graph,
            "end_to_end_us": e2e,
            "end_to_end_steady_us": e2e_steady,
            "stages": stages,
            "links": links,
            "restarts": self.restarts,
        })
    }

    /// The trace, typed (borrowing the profile), so that [`RunProfile::write`] streams it.
    fn trace(&self) -> Trace<'_> {
        let t0 = self
            .stages
            .iter()
            .flat_map(|s| s.events.iter().map(|e| e.start_ns))
            .min()
            .unwrap_or(0);
        let n_events: usize = self.stages.iter().map(|s| s.events.len()).sum();
        let mut ev = Vec::with_capacity(n_events + 3 * self.stages.len());
        // Stages sharing a pid (an in-process run) become threads 1, 2, … of it.
        let mut tids: Vec<(u32, u32)> = Vec::new();
        for (i, s) in self.stages.iter().enumerate() {
            let tid = match tids.iter_mut().find(|(p, _)| *p == s.pid) {
                Some((_, t)) => {
                    *t += 1;
                    *t
                }
                None => {
                    tids.push((s.pid, 1));
                    let names: Vec<&str> = self
                        .stages
                        .iter()
                        .filter(|o| o.pid == s.pid)
                        .map(|o| o.stage.as_str())
                        .collect();
                    let meta = |name, args| TraceEvent {
                        name,
                        ph: "M",
                        pid: s.pid,
                        tid: 1,
                        ts: None,
                        dur: None,
                        cat: None,
                        args,
                    };
                    ev.push(meta(
                        "process_name",
                        TraceArgs::Name {
                            name: names.join(", "),
                        },
                    ));
                    ev.push(meta(
                        "process_sort_index",
                        TraceArgs::Sort { sort_index: i },
                    ));
                    1
                }
            };
            ev.push(TraceEvent {
                name: "thread_name",
                ph: "M",
                pid: s.pid,
                tid,
                ts: None,
                dur: None,
                cat: None,
                args: TraceArgs::Label { name: &s.stage },
            });
            ev.extend(s.events.iter().map(|e| TraceEvent {
                name: &e.label,
                ph: "X",
                pid: s.pid,
                tid,
                ts: Some(e.start_ns.saturating_sub(t0) as f64 / 1000.0),
                dur: Some(e.dur_ns as f64 / 1000.0),
                cat: Some(&s.stage),
                args: TraceArgs::Seq { seq: e.seq },
            }));
        }
        Trace {
            trace_events: ev,
            display_time_unit: "ms",
        }
    }

    /// Chrome trace-event JSON (`{"traceEvents": [...], "displayTimeUnit": "ms"}`): per
    /// stage its process track (`process_name`, `process_sort_index` and `thread_name`
    /// metadata, `ph: "M"`, `pid` the stage's pid, `tid` 1) and one complete event per
    /// recorded message (`ph: "X"`, `name` its label, `cat` the stage, `ts`/`dur` in µs as
    /// `f64` relative to the earliest event of the run, `args: {seq}`). See the module doc
    /// for stages that share a pid.
    pub fn trace_json(&self) -> Value {
        serde_json::to_value(self.trace()).unwrap_or(Value::Null)
    }

    /// Writes `dir/report.json` (pretty) and `dir/trace.json` (compact, streamed),
    /// creating `dir`; errors name the file or directory.
    pub fn write(&self, dir: &Path) -> Result<(), ProfileError> {
        std::fs::create_dir_all(dir).map_err(|source| ProfileError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        write_json(&dir.join("report.json"), &self.report_json(), true)?;
        write_json(&dir.join("trace.json"), &self.trace(), false)
    }

    /// The plain-text table printed at the end of a run: one row per stage (stage, kind,
    /// msgs, service p50/p90/p99/max µs, wait p50 µs, cpu %), then one row per link
    /// (link, p50, p99 µs), then a line with frames, fps, the steady fps, the start-up,
    /// end-to-end p50/p99 µs and hops/frame.
    pub fn format_table(&self) -> String {
        let sw = self
            .stages
            .iter()
            .map(|s| s.stage.chars().count())
            .chain([5])
            .max()
            .unwrap_or(5);
        let kw = self
            .stages
            .iter()
            .map(|s| s.kind.chars().count())
            .chain([4])
            .max()
            .unwrap_or(4);
        let mut out = String::new();
        let _ = writeln!(
            out,
            "{:<sw$}  {:<kw$}  {:>8}  {:>10}  {:>10}  {:>10}  {:>10}  {:>11}  {:>6}",
            "stage", "kind", "msgs", "p50 µs", "p90 µs", "p99 µs", "max µs", "wait p50 µs", "cpu %",
        );
        for s in &self.stages {
            let cpu = s
                .cpu_pct()
                .map_or_else(|| "-".to_owned(), |c| format!("{c:.1}"));
            let q = &s.service_us;
            let _ = writeln!(
                out,
                "{:<sw$}  {:<kw$}  {:>8}  {:>10.1}  {:>10.1}  {:>10.1}  {:>10.1}  {:>11.1}  {:>6}",
                s.stage, s.kind, s.count, q.p50, q.p90, q.p99, q.max, s.wait_us.p50, cpu,
            );
        }
        let hops: Vec<&HopSummary> = self.stages.iter().flat_map(|s| &s.hops).collect();
        if !hops.is_empty() {
            let lw = hops
                .iter()
                .map(|h| h.link.chars().count())
                .chain([4])
                .max()
                .unwrap_or(4);
            let _ = writeln!(out, "{:<lw$}  {:>10}  {:>10}", "link", "p50 µs", "p99 µs");
            for h in hops {
                let _ = writeln!(
                    out,
                    "{:<lw$}  {:>10.1}  {:>10.1}",
                    h.link, h.latency_us.p50, h.latency_us.p99
                );
            }
        }
        let e2e = self.e2e().map_or_else(
            || "-".to_owned(),
            |e| format!("p50 {:.1} µs p99 {:.1} µs", e.p50, e.p99),
        );
        let _ = writeln!(
            out,
            "frames {}, fps {:.2} (over the run's wall time), steady {:.1} fps (frame 2's \
             row to the last), start-up {}, end-to-end {}, hops/frame {:.2}",
            self.frames,
            self.fps(),
            self.steady_fps(),
            self.startup_ms()
                .map_or_else(|| "-".to_owned(), |m| format!("{m:.1} ms")),
            e2e,
            self.hops_per_frame()
        );
        for s in self.stages.iter().filter(|s| !s.health.is_empty()) {
            let counts: Vec<String> = s.health.iter().map(|(k, n)| format!("{n} {k}")).collect();
            let _ = writeln!(out, "health of `{}`: {}", s.stage, counts.join(", "));
        }
        for r in &self.restarts {
            let _ = writeln!(
                out,
                "restart {} of `{}` at {:.2} s, frame {}, after {}{}",
                r.restart,
                r.stage,
                r.at_s,
                r.frame,
                r.status,
                if r.last_error.is_empty() {
                    String::new()
                } else {
                    format!(": {}", r.last_error)
                }
            );
        }
        out
    }
}

fn write_json<T: Serialize>(path: &Path, value: &T, pretty: bool) -> Result<(), ProfileError> {
    let io_err = |source| ProfileError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut w = Vec::new();
    let written = if pretty {
        serde_json::to_writer_pretty(&mut w, value)
    } else {
        serde_json::to_writer(&mut w, value)
    };
    written.map_err(|e| ProfileError::Json {
        path: path.to_path_buf(),
        source: e,
    })?;
    w.push(b'\n');
    // Whole or not at all: a report under its final name is complete.
    crate::io::write_atomic(path, &w).map_err(io_err)
}
