//! Helpers shared by the integration tests that drive the `facetrack` binary.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;

/// The `facetrack` binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_facetrack"))
}

/// A fresh, empty temporary folder unique to this test process and `name`.
pub fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("ft-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `facetrack track --input VIDEO --init INIT --out OUT`.
pub fn track_cmd(video: &Path, init: &Path, out: &Path) -> Command {
    let mut c = bin();
    c.arg("track")
        .arg("--input")
        .arg(video)
        .arg("--init")
        .arg(init)
        .arg("--out")
        .arg(out);
    c
}

/// Runs `cmd`, asserts success, returns stdout followed by stderr.
pub fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{cmd:?} failed:\n{text}");
    text
}

/// Runs `cmd`, asserts failure without a panic, returns stderr.
pub fn run_err(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let text = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!out.status.success(), "{cmd:?} should fail");
    assert!(!text.contains("panicked"), "{cmd:?} panicked:\n{text}");
    text
}
