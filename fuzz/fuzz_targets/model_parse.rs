//! `Model::parse` on raw bytes (the integrity checks) and on the same bytes resealed (length
//! field and CRC-32 fixed, so mutations reach every record), then every accessor of an
//! accepted model: none may panic, and an accepted model's tables must be self-consistent.
#![no_main]

use autoscaler::Model;
use autoscaler_fuzz::resealed;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = Model::parse(data);
    let blob = resealed(data);
    let Ok(model) = Model::parse(&blob) else {
        return;
    };
    assert_eq!(model.layer_records().len(), model.layer_count());
    for i in 0..model.layer_count() {
        let layer = model.layer(i).expect("every listed layer has tensors");
        let out = usize::from(layer.record.out_channels);
        for c in 0..out {
            assert!(layer.bias(c).is_some() && layer.multiplier(c).is_some());
            assert!(layer.shift(c).is_some());
        }
    }
    let _ = model.softmax_table();
    let _ = (
        model.descriptor_channels(),
        model.descriptor_scale(),
        model.unit_scale(),
    );
    let graph = model.graph();
    for op in graph.ops() {
        if let Some(layer) = op.layer() {
            assert!(
                layer < model.layer_count(),
                "an op names a layer the table lacks"
            );
        }
    }
});
