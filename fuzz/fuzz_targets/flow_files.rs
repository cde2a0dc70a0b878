//! The tools' flow and disparity readers — Middlebury `.flo`, KITTI flow and disparity PNG,
//! PFM — on fuzzed bytes (the first byte picks the reader). Whatever a reader accepts, its
//! writer encodes and the reader reads back to the same values.
#![no_main]

use autoscaler_tools::flow_io::{
    decode_disparity_png, decode_kitti_flow_png, encode_disparity_png, encode_flo,
    encode_kitti_flow_png, encode_pfm, parse_flo, parse_pfm, Disparity, Flow,
};
use libfuzzer_sys::fuzz_target;

/// NaN-safe equality of values (the readers keep NaN and infinity where a format allows them).
fn same<T: std::fmt::Debug>(a: &T, b: &T) -> bool {
    format!("{a:?}") == format!("{b:?}")
}

fuzz_target!(|data: &[u8]| {
    let Some((&which, bytes)) = data.split_first() else {
        return;
    };
    match which % 4 {
        0 => {
            if let Ok(flow) = parse_flo(bytes) {
                let again = parse_flo(&encode_flo(&flow)).expect("an encoded .flo parses");
                assert!(same(&flow, &again), ".flo round trip");
            }
        }
        1 => {
            if let Ok(flow) = decode_kitti_flow_png(bytes) {
                let png = encode_kitti_flow_png(&flow).expect("a decoded KITTI flow encodes");
                let again: Flow = decode_kitti_flow_png(&png).expect("an encoded flow PNG decodes");
                assert!(same(&flow, &again), "KITTI flow PNG round trip");
            }
        }
        2 => {
            if let Ok(disparity) = decode_disparity_png(bytes, None) {
                let png =
                    encode_disparity_png(&disparity, 256.0).expect("a KITTI disparity encodes");
                let again: Disparity =
                    decode_disparity_png(&png, None).expect("an encoded disparity PNG decodes");
                assert!(same(&disparity, &again), "KITTI disparity PNG round trip");
            }
        }
        _ => {
            if let Ok(pfm) = parse_pfm(bytes) {
                let encoded = encode_pfm(&pfm).expect("a parsed PFM encodes");
                let again = parse_pfm(&encoded).expect("an encoded PFM parses");
                assert!(same(&pfm, &again), "PFM round trip");
                let _ = Disparity::from_pfm(&pfm);
                let _ = Flow::from_pfm(&pfm);
            }
        }
    }
});
