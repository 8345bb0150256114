//! Fuzzes the RON graph parser and validator: any text must give a valid graph or one
//! error with a position, never a panic.
#![no_main]

use facetrack::graph::{parse, GraphError};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    match parse(text, "fuzz.ron") {
        Ok(g) => {
            let _ = facetrack::graph::to_dot(&g);
        }
        Err(GraphError::Invalid { location, .. }) => {
            assert!(location.line >= 1 && location.col >= 1, "{location}")
        }
        Err(e) => panic!("unexpected error kind: {e}"),
    }
});
