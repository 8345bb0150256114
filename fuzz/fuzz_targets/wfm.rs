//! Fuzzes the Candide `.wfm` parser: any bytes must give a model or an error, never a
//! panic, and an error must name a line inside the input.
#![no_main]

use facetrack::model::wfm::{parse_wfm, WfmError};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let text = String::from_utf8_lossy(data);
    match parse_wfm(&text, "fuzz.wfm") {
        Ok(_) => {}
        Err(WfmError::Syntax { line, .. }) => {
            assert!(
                line >= 1 && line <= text.lines().count().max(1),
                "line {line}"
            )
        }
        Err(e) => panic!("unexpected error kind: {e}"),
    }
});
