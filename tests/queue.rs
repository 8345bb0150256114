//! `facetrack enqueue` and `facetrack worker` against a real NATS server (Debian 12's
//! `nats-server` 2.9.10, which tools/setup installs), started here on a free loopback
//! port with JetStream and a temporary store, and killed at the end (a guard: also when
//! a test fails). A worker is killed (SIGKILL) in the middle of a video; the video is
//! redelivered and done by a second worker, as `track` does it.
mod common;

use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{bin, run_err, run_ok, synth_then_track, tmp};

/// A nats-server of this test, killed when dropped.
struct Nats {
    child: Child,
    url: String,
}

impl Drop for Nats {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn start_nats(dir: &Path) -> Nats {
    let port = free_port();
    let store = dir.join("js-store");
    let log = std::fs::File::create(dir.join("nats-server.log")).unwrap();
    let child = Command::new("nats-server")
        .args(["-a", "127.0.0.1", "-p", &port.to_string(), "-js", "-sd"])
        .arg(&store)
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .unwrap_or_else(|e| {
            panic!("cannot start nats-server ({e}): install it (tools/setup installs Debian's nats-server)")
        });
    let nats = Nats {
        child,
        url: format!("nats://127.0.0.1:{port}"),
    };
    let t = Instant::now();
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t.elapsed() < Duration::from_secs(20),
            "nats-server did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    nats
}

/// Publishes `payload` on the work subject, as a foreign client would.
fn publish_raw(url: &str, payload: Vec<u8>) {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let js = async_nats::jetstream::new(async_nats::connect(url).await.unwrap());
        js.publish(facetrack::app::batch::queue::SUBJECT, payload.into())
            .await
            .unwrap()
            .await
            .unwrap();
    });
}

/// A worker with a 2 s ack wait and 2 deliveries per video, idle exit after `idle` s.
fn worker(url: &str, out: &Path, idle: &str) -> Command {
    let mut c = bin();
    c.args(["worker", "--queue", url, "--ack-wait", "2"])
        .args(["--max-deliver", "2", "--idle-exit", idle, "--out"])
        .arg(out);
    c
}

/// A clip of `frames` frames in `dir/sub` and `track`'s states.csv of it.
fn clip(dir: &Path, sub: &str, frames: usize) -> (PathBuf, Vec<u8>) {
    let (syn, trk) = (dir.join(sub), dir.join(format!("track-{sub}")));
    synth_then_track(&syn, &trk, frames, None);
    (syn, std::fs::read(trk.join("states.csv")).unwrap())
}

#[test]
fn a_killed_worker_loses_nothing_and_poison_does_not_loop() {
    let dir = tmp("queue");
    let nats = start_nats(&dir);
    let (long, long_states) = clip(&dir, "long", 150);
    let (short, short_states) = clip(&dir, "short", 40);
    std::fs::write(dir.join("bad.mp4"), b"not a video").unwrap();
    // Renamed so that the stems differ: long.avi, short.avi.
    std::fs::rename(long.join("video.avi"), dir.join("long.avi")).unwrap();
    std::fs::rename(short.join("video.avi"), dir.join("short.avi")).unwrap();
    let manifest = dir.join("list.txt");
    std::fs::write(
        &manifest,
        "long.avi init=long/init.ron\nshort.avi init=short/init.ron\nbad.mp4\n",
    )
    .unwrap();
    let text = run_ok(bin().args(["enqueue", "--queue", &nats.url]).arg(&manifest));
    assert!(text.contains("enqueued 3 videos"), "{text}");
    publish_raw(&nats.url, b"{\"video\": 1}".to_vec());

    // Worker A takes the first video and is killed while tracking it.
    let out = dir.join("out");
    let mut a = worker(&nats.url, &out, "4")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let partial = out.join("long.partial").join("states.csv");
    let t = Instant::now();
    while !partial.exists() {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "worker A never started"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    a.kill().unwrap();
    a.wait().unwrap();
    assert!(!out.join("long").exists(), "killed before it finished");

    // Worker B does the rest, the redelivered video too, and exits when idle.
    let b = common::output_of(&mut worker(&nats.url, &out, "4"));
    let stdout = String::from_utf8_lossy(&b.stdout);
    let stderr = String::from_utf8_lossy(&b.stderr);
    assert!(b.status.success(), "{stdout}\n{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    for (name, want) in [("long", &long_states), ("short", &short_states)] {
        let got = std::fs::read(out.join(name).join("states.csv")).unwrap();
        assert!(got == *want, "{name}: states.csv differs from track's");
    }
    assert!(!out.join("long.partial").exists());
    assert!(stdout.contains("long done: 150 frames"), "{stdout}");
    assert!(stdout.contains("short done: 40 frames"), "{stdout}");
    // The poison video: retried once, then recorded and terminated.
    assert!(
        stdout.contains("bad failed (delivery 1 of 2, will be retried)"),
        "{stdout}"
    );
    assert!(
        stdout.contains("bad failed (delivery 2 of 2, recorded in"),
        "{stdout}"
    );
    let rec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("bad.failed.json")).unwrap())
            .unwrap();
    assert_eq!(rec["deliveries"].as_i64(), Some(2));
    assert!(rec["error"].as_str().unwrap().contains("bad.mp4"), "{rec}");
    // The malformed message: a clear error, terminated.
    assert!(
        stderr.contains("message 4 of stream FACETRACK_VIDEOS: not a facetrack job"),
        "{stderr}"
    );
    assert!(
        stdout.contains("2 done, 0 skipped, 2 failed deliveries, 1 malformed"),
        "{stdout}"
    );

    // A redelivered finished video is not tracked again.
    let job = format!(
        "{{\"input\": \"{}\", \"name\": \"short\", \"init\": \"{}\"}}",
        dir.join("short.avi").display(),
        short.join("init.ron").display()
    );
    publish_raw(&nats.url, job.into_bytes());
    let text = run_ok(&mut worker(&nats.url, &out, "1"));
    assert!(text.contains("short skipped"), "{text}");
    assert!(text.contains("0 done, 1 skipped"), "{text}");
}

#[test]
fn an_unreachable_server_is_one_clear_error() {
    let dir = tmp("queue-down");
    let port = free_port(); // nothing listens there
    let url = format!("nats://127.0.0.1:{port}");
    let err = run_err(
        bin()
            .args(["worker", "--queue", &url, "--out"])
            .arg(dir.join("out")),
    );
    assert!(
        err.contains(&format!("cannot reach the NATS server at {url}")),
        "{err}"
    );
    let manifest = dir.join("list.txt");
    std::fs::write(&manifest, "a.mp4\n").unwrap();
    let err = run_err(bin().args(["enqueue", "--queue", &url]).arg(&manifest));
    assert!(
        err.contains(&format!("cannot reach the NATS server at {url}")),
        "{err}"
    );
}
