//! The network as data: one list of ops, in topological order, that the parser validates, the
//! planner walks backwards (regions, halos, scratch, MACs) and [`crate::extract()`] walks
//! forwards.
//!
//! An op reads one main input — the net's input or an earlier op — and, for a residual conv, a
//! second tensor of its own shape. The feature net's input is the pyramid level (NUMERICS.md §2);
//! the attention net (§6) starts from the feature output F_1 and runs at the factor-1 level
//! only. The head fuses the 1×1 logits conv with the softmax of §6; its output is the attention
//! weights, not a map.
//!
//! A format-1 blob fixes the layout by its header (stem, two convs per residual block, no ReLU
//! after each net's last block, ReLU(F_1), head): [`Graph::from_header`] is the one place that
//! layout is spelt out. Each op also gets a buffer slot: ops whose lives do not overlap share
//! one, and a residual conv or a ReLU writes in place over the tensor it consumes last, so a
//! chain of residual blocks needs two activation buffers whatever its depth.

use crate::format::{Header, Variant, MAX_BLOCKS};

/// Largest number of ops: stem, 2 × 8 feature convs, ReLU, 2 × 8 attention convs, head.
pub const MAX_OPS: usize = 1 + 2 * MAX_BLOCKS as usize + 1 + 2 * MAX_BLOCKS as usize + 1;
/// Largest number of activation buffers a graph may need at once.
pub const MAX_SLOTS: usize = 4;

/// Which net an op belongs to: the feature net runs on every pyramid level, the attention net
/// on the factor-1 level only.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Net {
    /// The shared feature net (NUMERICS.md §4).
    Feature,
    /// The attention net's own part (NUMERICS.md §6).
    Attention,
}

/// Where an op's main input comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Input {
    /// The pyramid level (§1 values, zero point 0).
    Level,
    /// The output of op `.0` (an earlier index).
    Op(usize),
}

/// What an op computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpKind {
    /// A k×k convolution, stride 1, zero padding (k − 1)/2, of layer-table entry `layer`
    /// (NUMERICS.md §8), with the residual `residual` (an op of the same shape) added in place.
    Conv {
        /// Index into the blob's layer table.
        layer: usize,
        /// Spatial kernel k (1 or 3).
        kernel: usize,
        /// The op whose output is added (the block input).
        residual: Option<usize>,
        /// Whether the output is clamped at its zero point.
        relu: bool,
    },
    /// `max(x, z)` with the input's `(s, z)` (the attention net's ReLU(F_1), NUMERICS.md §6).
    Relu,
    /// The 1×1 logits conv of layer-table entry `layer` fused with the softmax over scales
    /// (NUMERICS.md §6); its output is Q15 attention weights at the factor-1 level.
    Head {
        /// Index into the blob's layer table.
        layer: usize,
    },
}

/// One node of the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Op {
    /// What it computes.
    pub kind: OpKind,
    /// Which net it belongs to.
    pub net: Net,
    /// Its main input.
    pub input: Input,
    /// Output channels.
    pub channels: usize,
    /// Activation buffer its output lives in (unused by the head).
    pub slot: usize,
}

impl Op {
    /// How far an output pixel's taps reach into the main input on each side: `(k − 1)/2`.
    pub fn reach(&self) -> usize {
        match self.kind {
            OpKind::Conv { kernel, .. } => kernel / 2,
            OpKind::Relu | OpKind::Head { .. } => 0,
        }
    }

    /// The layer-table entry whose weights the op uses.
    pub fn layer(&self) -> Option<usize> {
        match self.kind {
            OpKind::Conv { layer, .. } | OpKind::Head { layer } => Some(layer),
            OpKind::Relu => None,
        }
    }

    /// Whether the op overwrites, in its own slot, a tensor it consumes.
    pub fn in_place(&self) -> bool {
        matches!(
            self.kind,
            OpKind::Relu
                | OpKind::Conv {
                    residual: Some(_),
                    ..
                }
        )
    }
}

/// The op list of a model, with its buffer slots.
#[derive(Debug, Clone)]
pub struct Graph {
    ops: heapless::Vec<Op, MAX_OPS>,
    features: usize,
    slots: usize,
}

impl Graph {
    /// The graph a format-1 header describes (FORMAT.md §2's layer order: stem; feature block i
    /// conv1, conv2; attention block j conv1, conv2; head). The header must have passed
    /// [`Header::decode`], which bounds the block counts; `None` only if it did not.
    pub fn from_header(header: &Header) -> Option<Self> {
        let mut ops: heapless::Vec<Op, MAX_OPS> = heapless::Vec::new();
        let c = usize::from(header.channels);
        let mut layer = 0;
        let push = |ops: &mut heapless::Vec<Op, MAX_OPS>, kind, net, input| {
            ops.push(Op {
                kind,
                net,
                input,
                channels: c,
                slot: 0,
            })
            .ok()
            .map(|_| ops.len() - 1)
        };
        let conv = |layer: &mut usize, residual, relu| {
            *layer += 1;
            OpKind::Conv {
                layer: *layer - 1,
                kernel: 3,
                residual,
                relu,
            }
        };
        // NUMERICS.md §4, §6: every conv but a net's last is followed by ReLU.
        let stem = conv(&mut layer, None, true);
        let stem = push(&mut ops, stem, Net::Feature, Input::Level)?;
        let mut x = stem;
        for b in 0..header.feature_blocks {
            let last = b + 1 == header.feature_blocks;
            let c1 = conv(&mut layer, None, true);
            let c1 = push(&mut ops, c1, Net::Feature, Input::Op(x))?;
            let c2 = conv(&mut layer, Some(x), !last);
            x = push(&mut ops, c2, Net::Feature, Input::Op(c1))?;
        }
        let features = x;
        if header.variant == Variant::Attention {
            x = push(&mut ops, OpKind::Relu, Net::Attention, Input::Op(features))?;
            for b in 0..header.attention_blocks {
                let last = b + 1 == header.attention_blocks;
                let c1 = conv(&mut layer, None, true);
                let c1 = push(&mut ops, c1, Net::Attention, Input::Op(x))?;
                let c2 = conv(&mut layer, Some(x), !last);
                x = push(&mut ops, c2, Net::Attention, Input::Op(c1))?;
            }
            let head = push(
                &mut ops,
                OpKind::Head { layer },
                Net::Attention,
                Input::Op(x),
            )?;
            ops[head].channels = usize::from(header.scale_count);
        }
        let mut graph = Graph {
            ops,
            features,
            slots: 0,
        };
        graph.assign_slots()?;
        Some(graph)
    }

    /// The ops in topological order.
    pub fn ops(&self) -> &[Op] {
        &self.ops
    }

    /// Channels of an op's main input: the level's (`level_channels`) or the input op's.
    pub fn input_channels(&self, op: &Op, level_channels: usize) -> usize {
        match op.input {
            Input::Level => level_channels,
            Input::Op(j) => self.ops.get(j).map_or(0, |o| o.channels),
        }
    }

    /// Index of the op whose output is the feature map F (the feature net's last op).
    pub fn features(&self) -> usize {
        self.features
    }

    /// Number of activation buffers a run needs.
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// The ops that read op `i`'s output, as main input or residual.
    fn consumers(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        self.ops.iter().enumerate().filter_map(move |(j, op)| {
            let main = op.input == Input::Op(i);
            let res = matches!(op.kind, OpKind::Conv { residual: Some(r), .. } if r == i);
            (main || res).then_some(j)
        })
    }

    /// Gives every op a slot. An in-place op takes its consumed tensor's slot when that tensor
    /// dies there (and, for a residual conv, the main input lives elsewhere); any other op the
    /// lowest slot whose tenants are all dead before it. The feature output F is copied out for
    /// the fusion when it is computed, so it dies at its last consumer in the graph.
    fn assign_slots(&mut self) -> Option<()> {
        let n = self.ops.len();
        let mut last_use = [0usize; MAX_OPS];
        for i in 0..n {
            last_use[i] = self.consumers(i).max().unwrap_or(i);
        }
        let mut busy_until = [0usize; MAX_SLOTS];
        let mut used = 0;
        for i in 0..n {
            let op = self.ops[i];
            let slot_of = |input: Input, ops: &[Op]| match input {
                Input::Op(j) => Some(ops[j].slot),
                Input::Level => None,
            };
            let consumed = match op.kind {
                OpKind::Conv {
                    residual: Some(r), ..
                } => Some(r),
                OpKind::Relu => match op.input {
                    Input::Op(j) => Some(j),
                    Input::Level => None,
                },
                _ => None,
            };
            if matches!(op.kind, OpKind::Head { .. }) {
                continue; // writes attention weights, not a map
            }
            let reuse = consumed.filter(|&r| {
                let main_elsewhere = slot_of(op.input, &self.ops) != Some(self.ops[r].slot)
                    || matches!(op.kind, OpKind::Relu);
                last_use[r] == i && main_elsewhere
            });
            let slot = match reuse {
                Some(r) => self.ops[r].slot,
                None => {
                    let free = (0..MAX_SLOTS).find(|&s| s >= used || busy_until[s] < i)?;
                    used = used.max(free + 1);
                    free
                }
            };
            busy_until[slot] = busy_until[slot].max(last_use[i]);
            self.ops[i].slot = slot;
        }
        self.slots = used;
        Some(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::format::InputKind;

    fn header(variant: Variant, fb: u8, ab: u8, k: u8) -> Header {
        Header {
            total_len: 0,
            variant,
            input: InputKind::Rgb,
            channels: 8,
            scale_count: k,
            feature_blocks: fb,
            attention_blocks: ab,
            scale_num: [1, 2, 0, 0],
            scale_den: [1, 1, 0, 0],
            layer_count: 0,
            layer_table_offset: 0,
            fusion_offset: 0,
            softmax_offset: 0,
        }
    }

    #[test]
    fn attention_layout_walks_the_layer_table_in_order() {
        let g = Graph::from_header(&header(Variant::Attention, 2, 1, 2)).unwrap();
        let layers: heapless::Vec<usize, MAX_OPS> =
            g.ops().iter().filter_map(|op| op.layer()).collect();
        assert_eq!(&layers[..], &[0, 1, 2, 3, 4, 5, 6, 7]);
        assert_eq!(g.features(), 4);
        assert_eq!(g.ops()[5].kind, OpKind::Relu);
        assert_eq!(g.ops()[5].input, Input::Op(4));
        assert_eq!(g.ops()[8].kind, OpKind::Head { layer: 7 });
        assert_eq!(g.ops()[8].channels, 2);
        // Residual blocks ping-pong between two buffers; second convs write in place.
        let slots: heapless::Vec<usize, MAX_OPS> = g.ops().iter().map(|op| op.slot).collect();
        assert_eq!(&slots[..8], &[0, 1, 0, 1, 0, 0, 1, 0]);
        assert_eq!(g.slots(), 2);
    }

    #[test]
    fn single_has_no_attention_ops() {
        let g = Graph::from_header(&header(Variant::Single, 5, 0, 1)).unwrap();
        assert_eq!(g.ops().len(), 11);
        assert!(g.ops().iter().all(|op| op.net == Net::Feature));
        assert_eq!(g.features(), 10);
        assert_eq!(g.slots(), 2);
    }

    #[test]
    fn largest_graph_fits() {
        let g = Graph::from_header(&header(Variant::Attention, 8, 8, 2)).unwrap();
        assert_eq!(g.ops().len(), MAX_OPS);
    }
}
