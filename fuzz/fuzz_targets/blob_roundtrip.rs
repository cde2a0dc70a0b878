//! The blob writer against the parser: every model `Model::parse` accepts (a fuzzed blob,
//! resealed) is written again by `BlobSpec::write` from what the parser read, and the new blob
//! parses to the same header, records and tensors; writing that one gives the same bytes
//! (the writer's layout is canonical).
#![no_main]

use autoscaler::format::{
    BlobSpec, LayerRecord, LayerTensors, NetworkSpec, OpRecord, OP_RECORD_LEN,
};
use autoscaler::Model;
use autoscaler_fuzz::resealed;
use libfuzzer_sys::fuzz_target;

/// Tensors of one layer, owned.
struct Owned {
    record: LayerRecord,
    weights: Vec<i8>,
    bias: Vec<i32>,
    multipliers: Vec<i32>,
    shifts: Vec<u8>,
}

fn words(bytes: &[u8]) -> Vec<i32> {
    bytes
        .chunks_exact(4)
        .map(|w| i32::from_le_bytes([w[0], w[1], w[2], w[3]]))
        .collect()
}

/// The op table of a version-2 model (empty for version 1).
fn op_records(model: &Model<'_>) -> Vec<OpRecord> {
    let header = model.header();
    (0..usize::from(header.op_count))
        .map(|i| {
            let at = header.op_table_offset as usize + i * OP_RECORD_LEN;
            let record: &[u8; OP_RECORD_LEN] = model.bytes()[at..at + OP_RECORD_LEN]
                .try_into()
                .expect("op table inside the blob");
            OpRecord::decode(record, i as u16).expect("an accepted op table decodes")
        })
        .collect()
}

/// The blob `BlobSpec::write` makes of what `model` holds.
fn rewrite(model: &Model<'_>) -> Vec<u8> {
    let layers: Vec<Owned> = (0..model.layer_count())
        .map(|i| {
            let layer = model.layer(i).expect("listed layer");
            let (bias, multipliers, shifts) = layer.param_bytes();
            Owned {
                record: layer.record,
                weights: layer.weight_bytes().iter().map(|&b| b as i8).collect(),
                bias: words(bias),
                multipliers: words(multipliers),
                shifts: shifts.to_vec(),
            }
        })
        .collect();
    let tensors: Vec<LayerTensors<'_>> = layers
        .iter()
        .map(|l| LayerTensors {
            record: l.record,
            weights: &l.weights,
            bias: &l.bias,
            multipliers: &l.multipliers,
            shifts: &l.shifts,
        })
        .collect();
    let header = model.header();
    let ops = op_records(model);
    let network = if header.version == 1 {
        NetworkSpec::Blocks {
            feature_blocks: header.feature_blocks,
            attention_blocks: header.attention_blocks,
        }
    } else {
        NetworkSpec::Ops {
            normalize: model.normalize(),
            input_norm: model.input_norm(),
            norm_rounding: model.norm_rounding(),
            ops: &ops,
        }
    };
    let scales: Vec<(u8, u8)> = model.scale_fractions().collect();
    let softmax = model.softmax_table();
    let spec = BlobSpec {
        variant: model.variant(),
        input: model.input(),
        channels: header.channels,
        scales: &scales,
        network,
        layers: &tensors,
        fusion: *model.fusion(),
        softmax: softmax.as_ref(),
    };
    let mut blob = vec![0u8; spec.blob_len().expect("an accepted model fits the format")];
    spec.write(&mut blob)
        .expect("an accepted model can be written");
    blob
}

/// What must survive a rewrite, offsets left out (the writer chooses its own layout).
fn contents(model: &Model<'_>) -> String {
    let mut header = *model.header();
    header.total_len = 0;
    header.layer_table_offset = 0;
    header.fusion_offset = 0;
    header.softmax_offset = 0;
    header.op_table_offset = 0;
    let mut out = format!(
        "{header:?} {:?} {:?} {:?}",
        model.fusion(),
        model.softmax_table(),
        op_records(model)
    );
    for i in 0..model.layer_count() {
        let layer = model.layer(i).expect("listed layer");
        let mut record = layer.record;
        record.weights_offset = 0;
        record.bias_offset = 0;
        record.multiplier_offset = 0;
        record.shift_offset = 0;
        out += &format!(
            " {record:?} {:?} {:?}",
            layer.weight_bytes(),
            layer.param_bytes()
        );
    }
    out
}

fuzz_target!(|data: &[u8]| {
    let blob = resealed(data);
    let Ok(model) = Model::parse(&blob) else {
        return;
    };
    let again = rewrite(&model);
    let reparsed = Model::parse(&again).expect("the writer's blob parses");
    assert_eq!(
        contents(&model),
        contents(&reparsed),
        "the rewrite changed the model"
    );
    assert_eq!(
        rewrite(&reparsed),
        again,
        "the writer's layout is not canonical"
    );
});
