//! The network as data: one list of ops, in topological order, that the parser validates, the
//! planner walks backwards (regions, halos, scratch, MACs) and [`crate::extract()`] walks
//! forwards.
//!
//! An op reads one main input — the net's input or an earlier op — and, for a residual conv, a
//! concat or an add, a second op. The feature net's input is the pyramid level (NUMERICS.md §2);
//! the attention net (§6) starts from the feature output F_1 and runs at the factor-1 level
//! only; its last op is the head, whose K logits go to the softmax over scales. Ops live on
//! maps: a stride-2 conv makes a new map of half the size (rounded up), an upsample returns to
//! the map of the op it names, every other op stays on its input's map.
//!
//! The parser ([`crate::format`]) lowers a blob's op table — or, for format 1, the layout its
//! header's block counts fix — to these ops and checks them; this module imports nothing of the
//! format. Each op also gets a buffer slot when the graph is made: ops whose lives do not
//! overlap share one, and a residual conv or a ReLU writes in place over the tensor it
//! consumes last, so a chain of residual blocks needs two activation buffers whatever its
//! depth.

/// Largest number of ops.
pub const MAX_OPS: usize = 64;
/// Largest number of activation buffers a graph may need at once.
pub const MAX_SLOTS: usize = 8;

/// Which net an op belongs to: the feature net runs on every pyramid level, the attention net
/// on the factor-1 level only.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Net {
    /// The shared feature net (NUMERICS.md §4, §11).
    Feature,
    /// The attention net's own part (NUMERICS.md §6, §11).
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

/// A per-tensor requantization `rq(x − z, M, n)` (NUMERICS.md §8).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Requant {
    /// Multiplier `M`.
    pub multiplier: i32,
    /// Shift `n`.
    pub shift: u8,
}

/// What an op computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OpKind {
    /// A convolution of layer-table entry `layer` (NUMERICS.md §8, §11): kernel, depthwise or
    /// not, ReLU and the residual's requantization come from the layer record.
    Conv {
        /// Index into the blob's layer table.
        layer: usize,
        /// Spatial kernel k (1 or 3).
        kernel: usize,
        /// 1 or 2.
        stride: usize,
        /// Depthwise (one input channel per output channel).
        depthwise: bool,
        /// The op whose output is added (the block input).
        residual: Option<usize>,
        /// Whether the output is clamped at its zero point.
        relu: bool,
    },
    /// `max(x, z)` with the input's `(s, z)` (the attention net's ReLU(F_1), NUMERICS.md §6).
    Relu,
    /// Bilinear resampling to the map of op `to`, keeping the input's `(s, z)` (§11).
    Upsample {
        /// The op whose map size the output has.
        to: usize,
    },
    /// The main input's channels, then `second`'s, each requantized to the output (§11).
    Concat {
        /// The second input.
        second: usize,
        /// Requantization of the main input and of `second`.
        requant: [Requant; 2],
    },
    /// Main input plus `second`, each requantized to the output (§11).
    Add {
        /// The second input.
        second: usize,
        /// Requantization of the main input and of `second`.
        requant: [Requant; 2],
        /// Whether the sum is clamped at its zero point.
        relu: bool,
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
    /// Output zero point.
    pub zero: i8,
    /// Activation buffer its output lives in.
    pub slot: usize,
}

impl Op {
    /// How far an output pixel's taps reach into the main input on each side: `(k − 1)/2`.
    pub fn reach(&self) -> usize {
        match self.kind {
            OpKind::Conv { kernel, .. } => kernel / 2,
            _ => 0,
        }
    }

    /// The layer-table entry whose weights the op uses.
    pub fn layer(&self) -> Option<usize> {
        match self.kind {
            OpKind::Conv { layer, .. } => Some(layer),
            _ => None,
        }
    }

    /// The op's second input: a conv's residual, a concat's or an add's second operand.
    pub fn second(&self) -> Option<usize> {
        match self.kind {
            OpKind::Conv { residual, .. } => residual,
            OpKind::Concat { second, .. } | OpKind::Add { second, .. } => Some(second),
            _ => None,
        }
    }

    /// The tensor the op may overwrite in its own slot: a residual conv's residual, a ReLU's
    /// input. Whether it does is the slots' decision ([`Graph::in_place`]).
    fn consumed(&self) -> Option<usize> {
        match (self.kind, self.input) {
            (
                OpKind::Conv {
                    residual: Some(r), ..
                },
                _,
            ) => Some(r),
            (OpKind::Relu, Input::Op(j)) => Some(j),
            _ => None,
        }
    }
}

/// The op list of a model, with its buffer slots.
#[derive(Debug, Clone)]
pub struct Graph {
    ops: heapless::Vec<Op, MAX_OPS>,
    features: usize,
    head: Option<usize>,
    slots: usize,
    /// Whether op `i` is a projection the streamed schedule runs ahead ([`Graph::runs_ahead`]);
    /// bytes, not bits of a `u64`: the schedule asks per op and wave, and a 64-bit shift is
    /// several instructions on Cortex-M.
    ahead: [bool; MAX_OPS],
    /// For an op that reads the level and that the streamed schedule computes only when its
    /// consumer is about to read its rows ([`Graph::on_demand`]), that consumer; `u8::MAX` for
    /// the others.
    on_demand: [u8; MAX_OPS],
}

impl Graph {
    /// The graph of `ops` (in topological order; slots left to this function), whose op
    /// `features` outputs F and, for attention models, op `head` the K logits: every op gets
    /// its buffer slot ([`Op::slot`]) and the streamed schedule its marks. `None` if the ops
    /// need more than [`MAX_SLOTS`] buffers at once. [`crate::format`] lowers a blob's op
    /// table (or a format-1 layout) to the ops and checks them first.
    pub(crate) fn new(
        ops: heapless::Vec<Op, MAX_OPS>,
        features: usize,
        head: Option<usize>,
    ) -> Option<Self> {
        let mut graph = Graph {
            ops,
            features,
            head,
            slots: 0,
            ahead: [false; MAX_OPS],
            on_demand: [u8::MAX; MAX_OPS],
        };
        graph.assign_slots()?;
        graph.mark_streaming();
        Some(graph)
    }

    /// The ops in topological order.
    pub fn ops(&self) -> &[Op] {
        &self.ops
    }

    /// Index of the op whose output is the feature map F (the feature net's last op).
    pub fn features(&self) -> usize {
        self.features
    }

    /// Index of the attention head (K logits), for attention models.
    pub fn head(&self) -> Option<usize> {
        self.head
    }

    /// Number of activation buffers a run needs.
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// Whether op `i` overwrites, in its own slot, the tensor it consumes: a ReLU or a
    /// residual conv given that tensor's slot. A residual read again by a later op keeps its
    /// slot, and the conv gets one of its own, which the plan must size for it (a fuzzed
    /// graph whose residual an Add also read ran out of its slot untiled, issue 41).
    pub fn in_place(&self, i: usize) -> bool {
        self.ops
            .get(i)
            .and_then(|op| op.consumed().map(|r| (op, r)))
            .is_some_and(|(op, r)| self.ops.get(r).is_some_and(|t| t.slot == op.slot))
    }

    /// Channels of an op's main input: the level's (`level_channels`) or the input op's.
    pub fn input_channels(&self, op: &Op, level_channels: usize) -> usize {
        match op.input {
            Input::Level => level_channels,
            Input::Op(j) => self.ops.get(j).map_or(0, |o| o.channels),
        }
    }

    /// Whether the streamed schedule computes op `i`'s rows as soon as its input holds them,
    /// not when a consumer first needs them: a 1×1 conv (no look-ahead) of the same net with
    /// fewer channels than its input, where that input has another consumer too — a skip
    /// connection's projection. Why: the projection is read late (by a decoder concat), so run
    /// on demand it kept its wider input for all of that lag; run ahead, the input is freed as
    /// soon as its other readers pass, and the lag is held at the projection's width. A model
    /// with a 24→8 projection on its first skip held 18 rows of 24 channels; ahead, 3 of them
    /// and 19 of 8 (−33 KB of 295 KB at 160×120). Which op computes a row when does not change
    /// any value.
    pub fn runs_ahead(&self, i: usize) -> bool {
        self.ahead.get(i).copied().unwrap_or(false)
    }

    /// The consumer whose next row, once its other input is ready for it, is the only time the
    /// streamed schedule computes op `i`'s rows (not as soon as the level holds them), if op `i`
    /// is such an op: it reads the level alone (no second input), is neither F nor the head,
    /// and has exactly one consumer. Why: its input is never held (each reader of the level
    /// keeps its own window, made again from the caller's image), so computing late holds
    /// nothing, while computing early held its output until a late consumer came: the MCU
    /// model's `full` (3×3, 12 channels at full resolution) held 8 rows for the decoder conv
    /// that reads it after the deep path, 13 KB of 312 KB at 160×120. One consumer, so the
    /// test per wave is one lookup (with every consumer scanned it cost 0.4 % of the MCU
    /// model's instructions on the M7). Which op computes a row when does not change any value.
    pub fn on_demand(&self, i: usize) -> Option<usize> {
        self.on_demand
            .get(i)
            .filter(|&&c| c != u8::MAX)
            .map(|&c| usize::from(c))
    }

    /// Marks the ops the streamed schedule runs ahead ([`Graph::runs_ahead`]) and on demand
    /// ([`Graph::on_demand`]).
    fn mark_streaming(&mut self) {
        let mut on_demand = [u8::MAX; MAX_OPS];
        for (i, op) in self.ops.iter().enumerate() {
            let mut consumers = self.consumers(i);
            if let (Some(c), None) = (consumers.next(), consumers.next()) {
                if op.input == Input::Level
                    && op.second().is_none()
                    && i != self.features
                    && self.head != Some(i)
                {
                    // MAX_OPS ≤ 255: an op index fits u8 and is never u8::MAX.
                    on_demand[i] = c as u8;
                }
            }
        }
        self.on_demand = on_demand;
        let mut ahead = [false; MAX_OPS];
        for (i, op) in self.ops.iter().enumerate() {
            let OpKind::Conv { kernel: 1, .. } = op.kind else {
                continue;
            };
            let Input::Op(j) = op.input else {
                continue;
            };
            let input = &self.ops[j];
            if input.net == op.net && op.channels < input.channels && self.consumers(j).count() >= 2
            {
                ahead[i] = true;
            }
        }
        self.ahead = ahead;
    }

    /// The ops that read op `i`'s output, as main or second input.
    pub(crate) fn consumers(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        self.ops.iter().enumerate().filter_map(move |(j, op)| {
            (op.input == Input::Op(i) || op.second() == Some(i)).then_some(j)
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
            let reuse = op.consumed().filter(|&r| {
                let main_elsewhere = matches!(op.kind, OpKind::Relu)
                    || slot_of(op.input, &self.ops) != Some(self.ops[r].slot);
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
