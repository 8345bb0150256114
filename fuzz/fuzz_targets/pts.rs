//! Fuzzes the 68-point `.pts` parser: any text must give 68 finite points or an error,
//! never a panic.
#![no_main]

use facetrack::io::pts::{parse_pts, PtsError, N_PTS};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match parse_pts(text, "fuzz.pts") {
        Ok(p) => {
            assert_eq!(p.len(), N_PTS);
            assert!(p.iter().flatten().all(|v| v.is_finite()));
        }
        Err(PtsError::Syntax { line, .. }) => {
            assert!(line >= 1 && line <= text.lines().count() + 1, "line {line}")
        }
        Err(e) => panic!("unexpected error kind: {e}"),
    }
});
