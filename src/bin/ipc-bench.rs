//! `ipc-bench`: baseline latency of the shared-memory transport.
//!
//! Event-driven ping-pong between this process and a copy of itself (spawned with
//! `--peer`), raw iceoryx2 against `facetrack::pipeline::ipc`, for a 320x240 gray frame,
//! a 1280x720 BGR frame and a 256-byte state. Usage: `ipc-bench [--iterations N]
//! [--idle-secs S]`.

use std::process::ExitCode;
use std::time::Duration;

use facetrack::pipeline::bench_ipc::{
    format_table, measure_idle_cpu, run_bench, run_peer, PEER_ARG,
};

fn main() -> ExitCode {
    facetrack::pipeline::process::quiet_iceoryx2();
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some(PEER_ARG) {
        return match run_peer(&args[2..]) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("ipc-bench peer: {e}");
                ExitCode::FAILURE
            }
        };
    }
    let mut iterations = 2000usize;
    let mut idle_secs = 2u64;
    let mut it = args.iter().skip(1);
    while let Some(a) = it.next() {
        let value = it.next().and_then(|v| v.parse::<u64>().ok());
        match (a.as_str(), value) {
            ("--iterations", Some(v)) => iterations = v as usize,
            ("--idle-secs", Some(v)) => idle_secs = v,
            _ => {
                eprintln!("usage: ipc-bench [--iterations N] [--idle-secs S]");
                return ExitCode::FAILURE;
            }
        }
    }
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => {
            eprintln!("ipc-bench: cannot locate this executable: {e}");
            return ExitCode::FAILURE;
        }
    };
    let started = std::time::Instant::now();
    match run_bench(&exe, iterations) {
        Ok(rows) => {
            println!("{iterations} round trips per message size (after 100 warm-up)");
            print!("{}", format_table(&rows));
            if let (Some(small), Some(big)) = (rows.first(), rows.get(1)) {
                println!(
                    "per-hop p50 76.8 KB -> 2.76 MB (36x the bytes): raw {:.1} -> {:.1} µs, wrapped {:.1} -> {:.1} µs; a copy would add {:.0} µs per hop",
                    small.raw.p50_us / 2.0,
                    big.raw.p50_us / 2.0,
                    small.wrapped.p50_us / 2.0,
                    big.wrapped.p50_us / 2.0,
                    big.memcpy_us
                );
            }
        }
        Err(e) => {
            eprintln!("ipc-bench: {e}");
            return ExitCode::FAILURE;
        }
    }
    if idle_secs > 0 {
        let span = Duration::from_secs(idle_secs);
        match measure_idle_cpu(span) {
            Ok(cpu) => println!(
                "idle Waiter: {:.1} ms CPU over {idle_secs} s ({:.3} %)",
                cpu.as_secs_f64() * 1e3,
                100.0 * cpu.as_secs_f64() / span.as_secs_f64()
            ),
            Err(e) => eprintln!("ipc-bench: idle measurement failed: {e}"),
        }
    }
    println!("total {:.1} s", started.elapsed().as_secs_f64());
    ExitCode::SUCCESS
}
