//! The descriptor `.npy` reader (`autoscaler match` and `eval` read what `extract` wrote) on
//! fuzzed bytes: whatever it accepts, the writer encodes and the reader reads back the same.
#![no_main]

use std::path::Path;

use autoscaler_tools::npy::{descriptors_from_bytes, encode_descriptors};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let path = Path::new("fuzz.npy");
    if let Ok(map) = descriptors_from_bytes(data, path) {
        let bytes = encode_descriptors(&map).expect("a read map encodes");
        let again = descriptors_from_bytes(&bytes, path).expect("an encoded map reads");
        assert!(
            format!("{map:?}") == format!("{again:?}"),
            ".npy round trip"
        );
    }
});
