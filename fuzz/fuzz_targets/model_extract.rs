//! Parse + `scratch_len` + `extract` of a fuzzed (resealed) blob on a tiny image with a
//! fuzzed schedule (tiles, streamed bands, parts) and every kernel this CPU runs: an accepted
//! model gives the bytes of its untiled portable run under every schedule and kernel.
//! Input: 4 schedule bytes, 3 image-size bytes, 1 pixel seed, then the blob.
#![no_main]

use autoscaler::Model;
use autoscaler_fuzz::{check_schedules, resealed, schedule, take, TestImage};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut data = data;
    let schedule_bytes = take::<4>(&mut data);
    let sizes = take::<3>(&mut data);
    let [seed] = take::<1>(&mut data);
    let blob = resealed(data);
    let Ok(model) = Model::parse(&blob) else {
        return;
    };
    let image = TestImage::new(&model, sizes, seed);
    check_schedules(&model, &image, schedule(schedule_bytes));
});
