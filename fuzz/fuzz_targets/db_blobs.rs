//! Arbitrary bytes as database blobs: a keypoints/matches/descriptors/two-view row with fuzzed
//! rows, cols and data is stored raw through SQLite, then read through the typed API, which must
//! return Ok or Err, never panic.
//! The body is `endosfm_colmap::fuzzing::db_blobs`, which the stable harness runs too.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = endosfm_colmap::fuzzing::db_blobs(data);
});
