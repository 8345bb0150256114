//! `facetrack batch`: outputs equal to `track`'s, failures reported without stopping the
//! others, atomic outputs (a kill -9 mid-batch, a rerun that skips the finished), the
//! output-name rule for colliding stems, shards, and the deploy/ files.
mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{bin, root, run_err, run_ok, synth_then_track, tmp};
use serde_json::Value;

/// Two synthetic clips (both `video.avi`, so their stems collide) and a corrupt file,
/// the manifest listing them, and `track`'s states.csv of each clip.
struct Fixture {
    dir: PathBuf,
    manifest: PathBuf,
    /// (manifest path as written, track's states.csv bytes)
    clips: Vec<(String, Vec<u8>)>,
}

fn fixture(name: &str) -> Fixture {
    let dir = tmp(name);
    let mut clips = Vec::new();
    let mut text = String::from("# two clips and a corrupt file\n\n");
    for (sub, seed) in [("a", 1), ("b", 2)] {
        let trk = dir.join(format!("track-{sub}"));
        synth_then_track(&dir.join(sub), &trk, 40, Some(seed));
        text += &format!("{sub}/video.avi init={sub}/init.ron\n");
        clips.push((
            format!("{sub}/video.avi"),
            std::fs::read(trk.join("states.csv")).unwrap(),
        ));
    }
    std::fs::write(dir.join("bad.mp4"), b"this is not a video\n").unwrap();
    text += "bad.mp4\n";
    let manifest = dir.join("list.txt");
    std::fs::write(&manifest, text).unwrap();
    Fixture {
        dir,
        manifest,
        clips,
    }
}

fn sha8(s: &str) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(s.as_bytes())[..4]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn batch(manifest: &Path, out: &Path) -> std::process::Command {
    let mut c = bin();
    c.arg("batch").arg(manifest).arg("--out").arg(out);
    c
}

fn report(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn statuses(r: &Value) -> Vec<(String, String)> {
    r["videos"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| {
            (
                v["name"].as_str().unwrap().to_string(),
                v["status"].as_str().unwrap().to_string(),
            )
        })
        .collect()
}

/// No `NAME.partial` folder in `out`, and every folder a finished one.
fn only_finished(out: &Path) -> Vec<String> {
    let mut names = Vec::new();
    for e in std::fs::read_dir(out).unwrap().flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        if e.path().is_dir() {
            assert!(!n.ends_with(".partial"), "{n} left behind");
            assert!(
                e.path().join("batch-entry.json").is_file(),
                "{n} is not whole"
            );
            assert!(
                e.path().join("states.csv").is_file(),
                "{n} has no states.csv"
            );
            names.push(n);
        }
    }
    names.sort();
    names
}

#[test]
fn batch_equals_track_reports_failures_and_reruns_only_the_unfinished() {
    let f = fixture("batch");
    let out = f.dir.join("out");
    let names: Vec<String> = f
        .clips
        .iter()
        .map(|(w, _)| format!("video-{}", sha8(w)))
        .collect();

    // A kill -9 of the batch in the middle of a video leaves no half-finished output.
    let mut child = batch(&f.manifest, &out)
        .args(["--jobs", "1"])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    let partial = out.join(format!("{}.partial", names[0]));
    while !partial.join("states.csv").exists() && t.elapsed() < Duration::from_secs(60) {
        std::thread::sleep(Duration::from_millis(2));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    assert!(partial.is_dir(), "killed while tracking the first clip");
    assert!(!out.join(&names[0]).exists());
    only_finished_allowing_partial(&out);

    // The rerun clears the stale partial, tracks both clips as `track` does, reports the
    // corrupt file and exits non-zero.
    let err = run_err(batch(&f.manifest, &out).args(["--jobs", "2"]));
    assert!(err.contains("1 of 3 videos failed"), "{err}");
    assert!(err.contains("bad.mp4"), "{err}");
    assert_eq!(only_finished(&out), names);
    for ((_, want), name) in f.clips.iter().zip(&names) {
        let got = std::fs::read(out.join(name).join("states.csv")).unwrap();
        assert!(got == *want, "{name}: states.csv differs from track's");
        assert!(out.join(name).join("events.jsonl").is_file());
    }
    let r = report(&out.join("batch.json"));
    assert_eq!(
        statuses(&r),
        [
            (names[0].clone(), "done".into()),
            (names[1].clone(), "done".into()),
            ("bad".into(), "failed".into())
        ]
    );
    assert_eq!(
        (r["done"].as_u64(), r["failed"].as_u64()),
        (Some(2), Some(1))
    );
    assert_eq!(r["frames"].as_u64(), Some(80));
    assert_eq!(r["complete"], Value::Bool(true));
    let bad = &r["videos"][2];
    let e = bad["error"].as_str().unwrap();
    assert!(
        e.contains("bad.mp4") && e.contains("cannot open as a video"),
        "{e}"
    );
    assert_eq!(r["videos"][0]["frames"].as_u64(), Some(40));

    // A rerun skips the finished clips without touching them.
    let before = std::fs::metadata(out.join(&names[1]).join("states.csv"))
        .unwrap()
        .modified()
        .unwrap();
    let text = run_err(batch(&f.manifest, &out).args(["--jobs", "2"]));
    assert!(text.contains("1 of 3 videos failed"), "{text}");
    let r = report(&out.join("batch.json"));
    let st: Vec<String> = statuses(&r).into_iter().map(|(_, s)| s).collect();
    assert_eq!(st, ["skipped", "skipped", "failed"]);
    assert_eq!(r["videos"][1]["frames"].as_u64(), Some(40));
    let after = std::fs::metadata(out.join(&names[1]).join("states.csv"))
        .unwrap()
        .modified()
        .unwrap();
    assert_eq!(before, after);
}

/// Every folder but `NAME.partial` ones is whole.
fn only_finished_allowing_partial(out: &Path) {
    for e in std::fs::read_dir(out).unwrap().flatten() {
        let n = e.file_name().to_string_lossy().into_owned();
        if e.path().is_dir() && !n.ends_with(".partial") {
            assert!(
                e.path().join("batch-entry.json").is_file(),
                "{n} is not whole"
            );
        }
    }
}

#[test]
fn shards_cover_the_manifest_once_and_a_reused_name_is_an_error() {
    let dir = tmp("shards");
    // Missing videos fail at once: enough to see which shard takes which entry.
    let list: Vec<String> = (0..5).map(|i| format!("v{i}.mp4")).collect();
    let manifest = dir.join("list.txt");
    std::fs::write(&manifest, list.join("\n") + "\n").unwrap();
    let out = dir.join("out");
    let mut seen = Vec::new();
    for i in 0..2 {
        let err = run_err(batch(&manifest, &out).args(["--shard", &format!("{i}/2")]));
        assert!(err.contains("no such file"), "{err}");
        let r = report(&out.join(format!("batch-shard-{i}-of-2.json")));
        assert_eq!(r["shard"].as_str(), Some(format!("{i}/2").as_str()));
        let names: Vec<String> = statuses(&r).into_iter().map(|(n, _)| n).collect();
        let want: Vec<String> = (0..5)
            .filter(|k| k % 2 == i)
            .map(|k| format!("v{k}"))
            .collect();
        assert_eq!(names, want);
        seen.extend(names);
    }
    seen.sort();
    assert_eq!(seen, ["v0", "v1", "v2", "v3", "v4"]);

    // Bad shard values are clear errors.
    let err = run_err(batch(&manifest, &out).args(["--shard", "2/2"]));
    assert!(err.contains("--shard `2/2`"), "{err}");
    let err = run_err(batch(&manifest, &out).args(["--shards", "2"]));
    assert!(err.contains("JOB_COMPLETION_INDEX is not set"), "{err}");
    let err = run_err(
        batch(&manifest, &out)
            .env("SLURM_ARRAY_TASK_ID", "4")
            .env("SLURM_ARRAY_TASK_COUNT", "2"),
    );
    assert!(err.contains("SLURM_ARRAY_TASK_ID `4`"), "{err}");
    let err = run_err(batch(&manifest, &out).args(["--jobs", "0"]));
    assert!(err.contains("--jobs 0"), "{err}");
    // The report lag is the library tracker's, and needs the drift correction.
    let err = run_err(
        batch(&manifest, &out)
            .args(["--report-lag", "2", "--graph"])
            .arg(root().join("pipeline.ron")),
    );
    assert!(
        err.contains("--report-lag 2") && err.contains("--graph"),
        "{err}"
    );
    let err = run_err(batch(&manifest, &out).args(["--report-lag", "2", "--correct-every", "0"]));
    assert!(err.contains("--correct-every 0"), "{err}");

    // An output folder of another video with the same name is not taken as finished.
    let other = dir.join("other");
    std::fs::create_dir_all(other.join("v0")).unwrap();
    std::fs::write(
        other.join("v0").join("batch-entry.json"),
        r#"{"input": "/elsewhere/v0.mp4", "init": "auto", "frames": 3, "seconds": 1.0}"#,
    )
    .unwrap();
    let err = run_err(batch(&manifest, &other).args(["--shard", "0/5"]));
    assert!(
        err.contains("holds the outputs of /elsewhere/v0.mp4"),
        "{err}"
    );
}

/// The value of `key:` on its own line in `yaml`.
fn yaml_value<'a>(yaml: &'a str, key: &str) -> &'a str {
    yaml.lines()
        .map(str::trim)
        .find_map(|l| l.strip_prefix(&format!("{key}:")))
        .unwrap_or_else(|| panic!("no `{key}:` in the manifest"))
        .trim()
}

/// Runs `cmd` (a deployed command line, on a manifest of 5 missing videos) and returns
/// the names its shard report lists: the command is one `batch` accepts, and it picks
/// the shard the scheduler's variables say.
fn shard_names(cmd: &mut std::process::Command, report: &Path) -> Vec<String> {
    let err = run_err(cmd);
    assert!(err.contains("no such file"), "{err}");
    statuses(&self::report(report))
        .into_iter()
        .map(|(n, _)| n)
        .collect()
}

#[test]
fn deploy_files_run_commands_that_batch_accepts() {
    let dir = tmp("deploy");
    let list: Vec<String> = (0..5).map(|i| format!("v{i}.mp4")).collect();
    let manifest = dir.join("manifest.txt");
    std::fs::write(&manifest, list.join("\n") + "\n").unwrap();
    let out = dir.join("out");

    // Kubernetes: an Indexed Job whose container runs `facetrack batch ... --shards N`
    // with N = completions; run as pod 3 would be.
    let yaml = std::fs::read_to_string(root().join("deploy/k8s-indexed-job.yaml")).unwrap();
    assert_eq!(yaml_value(&yaml, "kind"), "Job");
    assert_eq!(yaml_value(&yaml, "completionMode"), "Indexed");
    assert_eq!(yaml_value(&yaml, "restartPolicy"), "Never");
    let completions: usize = yaml_value(&yaml, "completions").parse().unwrap();
    assert_eq!(yaml_value(&yaml, "parallelism"), completions.to_string());
    let command: Vec<String> = serde_json::from_str(yaml_value(&yaml, "command")).unwrap();
    assert_eq!(command, ["facetrack"]);
    let args: Vec<String> = serde_json::from_str(yaml_value(&yaml, "args")).unwrap();
    assert_eq!(args[0], "batch");
    let at = args.iter().position(|a| a == "--shards").unwrap();
    assert_eq!(args[at + 1], completions.to_string());
    let args: Vec<String> = args
        .iter()
        .map(|a| {
            a.replace("/data/manifest.txt", &manifest.display().to_string())
                .replace("/data/out", &out.display().to_string())
        })
        .collect();
    let mut c = bin();
    c.args(&args).env("JOB_COMPLETION_INDEX", "3");
    let report = out.join(format!("batch-shard-3-of-{completions}.json"));
    assert_eq!(shard_names(&mut c, &report), ["v3"]);

    // Slurm: the script itself, as array task 1 of its --array, with `facetrack` on PATH.
    let script = root().join("deploy/slurm-batch.sh");
    let text = std::fs::read_to_string(&script).unwrap();
    let array = text
        .lines()
        .find_map(|l| l.strip_prefix("#SBATCH --array="))
        .expect("an #SBATCH --array line");
    let (lo, hi) = array.split_once('-').unwrap();
    let (lo, hi): (usize, usize) = (lo.parse().unwrap(), hi.parse().unwrap());
    let count = hi - lo + 1;
    let bin_dir = Path::new(env!("CARGO_BIN_EXE_facetrack")).parent().unwrap();
    let path = format!("{}:{}", bin_dir.display(), std::env::var("PATH").unwrap());
    let mut c = std::process::Command::new("bash");
    c.arg(&script)
        .arg(&manifest)
        .arg(&out)
        .env("PATH", path)
        .env("SLURM_ARRAY_TASK_ID", (lo + 1).to_string())
        .env("SLURM_ARRAY_TASK_MIN", lo.to_string())
        .env("SLURM_ARRAY_TASK_COUNT", count.to_string())
        .env("SLURM_CPUS_PER_TASK", "2");
    let report = out.join(format!("batch-shard-1-of-{count}.json"));
    let want: Vec<String> = (0..5)
        .filter(|k| k % count == 1)
        .map(|k| format!("v{k}"))
        .collect();
    assert_eq!(shard_names(&mut c, &report), want);
}

#[test]
fn batch_with_a_graph_equals_run_in_process() {
    let dir = tmp("batch-graph");
    let syn = dir.join("clip");
    run_ok(
        bin()
            .args(["synth", "--scenario", "talk", "--frames", "30", "--out"])
            .arg(&syn),
    );
    let graph = root().join("pipeline.ron");
    let ran = dir.join("run");
    run_ok(
        bin()
            .arg("run")
            .arg(&graph)
            .arg("--in-process")
            .arg("--input")
            .arg(syn.join("video.avi"))
            .arg("--init")
            .arg(syn.join("init.ron"))
            .arg("--out")
            .arg(&ran),
    );
    let manifest = dir.join("list.txt");
    std::fs::write(&manifest, "clip/video.avi init=clip/init.ron\n").unwrap();
    let out = dir.join("out");
    run_ok(batch(&manifest, &out).arg("--graph").arg(&graph));
    let want = std::fs::read(ran.join("states.csv")).unwrap();
    let got = std::fs::read(out.join("video").join("states.csv")).unwrap();
    assert!(got == want, "states.csv differs from `run --in-process`'s");
    let r = report(&out.join("batch.json"));
    assert_eq!(r["videos"][0]["frames"].as_u64(), Some(30));
}
