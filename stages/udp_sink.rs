//! `facetrack-udp-sink`: a custom sink, written only against facetrack's public API, that
//! forwards every final state as one UDP datagram holding a JSON line. The example to
//! copy when writing a stage of your own; `pipelines/custom-sink.ron` plugs it in:
//!
//! ```ron
//! (
//!     name: "udp-sink",
//!     exec: "facetrack-udp-sink", // a bare name: found next to `facetrack`, then in PATH
//!     params: { "address": "127.0.0.1:9000" },
//!     ports: [(name: "final", direction: In, message: FinalState)],
//! ),
//! // and the link ("sink.final", "udp-sink.final")
//! ```
//!
//! The launcher starts it with the stage protocol's arguments
//! ([`facetrack::pipeline::process`]); it subscribes to the linked output, prints `ready`,
//! then sends `{"frame", "status", "rotation_deg": [x, y, z], "translation": [x, y, z],
//! "anim": [9], "latency_us"}` per frame to `address`, and exits when the run ends. A gap
//! in the frame numbers (a subscriber that fell more than its queue behind) is reported
//! on stderr and counted, never hidden.

use std::net::UdpSocket;
use std::process::ExitCode;

use anyhow::Context;
use facetrack::pipeline::ipc::Waiter;
use facetrack::pipeline::messages::{
    status_from_code, FinalStateMsg, LINEAGE_CAPTURE, LINEAGE_SINK,
};
use facetrack::pipeline::process::{next, CustomStage};

fn run() -> anyhow::Result<()> {
    let stage = CustomStage::start()?;
    let address = stage
        .param("address")
        .and_then(|v| v.as_str())
        .unwrap_or("127.0.0.1:9000")
        .to_string();
    let socket = UdpSocket::bind("0.0.0.0:0").context("binding a UDP socket")?;
    socket
        .connect(&address)
        .with_context(|| format!("parameter `address`: cannot reach {address}"))?;
    let finals = stage.subscriber::<FinalStateMsg>("final")?;
    let waiter = Waiter::new()?;
    let _w1 = waiter.watch(&finals)?;
    let _w2 = waiter.watch_shutdown(&stage.node)?;
    stage.ready()?;

    let run = stage.node.run_id().0;
    let (mut sent, mut gaps, mut expected) = (0u64, 0u64, None::<u64>);
    while let Some((m, _)) = next(&finals, &waiter, "a final state")? {
        m.validate(run)?;
        let s = &m.state;
        if let Some(e) = expected {
            if s.seq != e {
                gaps += s.seq.saturating_sub(e);
                eprintln!(
                    "warning: frames {e}..{} never arrived (this sink fell behind)",
                    s.seq
                );
            }
        }
        expected = Some(s.seq + 1);
        let lat = (s.lineage[LINEAGE_CAPTURE] > 0 && s.lineage[LINEAGE_SINK] > 0)
            .then(|| (s.lineage[LINEAGE_SINK] - s.lineage[LINEAGE_CAPTURE]) as f64 / 1e3);
        let line = serde_json::json!({
            "frame": s.seq,
            "status": status_from_code(s.status).map(|st| st.as_str()).unwrap_or("?"),
            "rotation_deg": [s.b[0].to_degrees(), s.b[1].to_degrees(), s.b[2].to_degrees()],
            "translation": [s.b[3], s.b[4], s.b[5]],
            "anim": &s.b[6..],
            "latency_us": lat,
        });
        socket
            .send(line.to_string().as_bytes())
            .with_context(|| format!("sending to {address}"))?;
        sent += 1;
    }
    println!("udp-sink: {sent} datagrams to {address}, {gaps} frames missed");
    if gaps > 0 {
        anyhow::bail!("{gaps} frames never reached this sink");
    }
    Ok(())
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
