//! The streamed schedule's rows ([`super::Schedule::Rows`]): per strip of a band, the rows every
//! op computes anew and the window its ring must hold.

use crate::graph::{Graph, Input, Net, OpKind, MAX_OPS};

use super::{conv_reads, hull, resample_reads, AxisRegions, AxisSummary, Geometry, Interval};

/// The rows one strip of a streamed band ([`Schedule::Rows`]) computes and keeps, at one
/// scale: for every op the rows no earlier strip of the band computed, and the window of rows
/// that must be in its ring while the strip runs (what its consumers read for their new rows,
/// and its own new rows). The same function sizes the rings (the plan) and places them (the
/// run), so the two cannot disagree.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StreamStep {
    pub new: [Interval; MAX_OPS],
    pub resident: [Interval; MAX_OPS],
    pub pyramid_new: Interval,
    pub pyramid_resident: Interval,
}

/// What a band has computed so far at one scale: the end of every op's rows and the level's.
#[derive(Debug, Clone, Copy)]
pub(crate) struct StreamDone {
    pub ops: [usize; MAX_OPS],
    pub pyramid: usize,
}

impl StreamDone {
    pub const START: StreamDone = StreamDone {
        ops: [0; MAX_OPS],
        pyramid: 0,
    };
}

fn after(need: Interval, done: usize) -> Interval {
    if need.end <= done || need.is_empty() {
        Interval::default()
    } else {
        Interval {
            start: need.start.max(done),
            end: need.end,
        }
    }
}

fn window(reads: Interval, new: Interval, need: Interval) -> Interval {
    let first = hull(reads, new);
    if first.is_empty() {
        Interval::default()
    } else {
        Interval {
            start: first.start,
            end: need.end,
        }
    }
}

impl Geometry {
    /// The strip whose needs are `cur` (its [`Geometry::axis`] on y), after `done`; `done` is
    /// advanced past it.
    pub fn stream_step(
        &self,
        graph: &Graph,
        k: usize,
        cur: &AxisRegions,
        done: &mut StreamDone,
    ) -> StreamStep {
        let ops = graph.ops();
        let mut step = StreamStep {
            new: [Interval::default(); MAX_OPS],
            resident: [Interval::default(); MAX_OPS],
            pyramid_new: after(cur.pyramid, done.pyramid),
            pyramid_resident: Interval::default(),
        };
        for (i, op) in ops.iter().enumerate() {
            if self.runs(op.net, k) {
                step.new[i] = after(cur.ops[i], done.ops[i]);
            }
        }
        let mut reads = [Interval::default(); MAX_OPS];
        let mut level_reads = Interval::default();
        let f = graph.features();
        reads[f] = cur.q;
        if let Some(h) = graph.head().filter(|_| self.runs(Net::Attention, k)) {
            reads[h] = cur.ops[h];
        }
        for (i, op) in ops.iter().enumerate() {
            let new = step.new[i];
            if new.is_empty() {
                continue;
            }
            let input = cur.input_map(op);
            let read = match op.kind {
                OpKind::Conv { kernel, stride, .. } => conv_reads(new, kernel, stride, input),
                OpKind::Upsample { .. } => resample_reads(new.start, new.end, input, cur.maps[i]),
                _ => new,
            };
            match op.input {
                Input::Op(j) => reads[j] = hull(reads[j], read),
                Input::Level => level_reads = hull(level_reads, read),
            }
            if let Some(b) = op.second() {
                reads[b] = hull(reads[b], new);
            }
        }
        for (i, op) in ops.iter().enumerate() {
            if self.runs(op.net, k) {
                step.resident[i] = window(reads[i], step.new[i], cur.ops[i]);
                done.ops[i] = done.ops[i].max(cur.ops[i].end);
            }
        }
        step.pyramid_resident = window(level_reads, step.pyramid_new, cur.pyramid);
        done.pyramid = done.pyramid.max(cur.pyramid.end);
        step
    }
}

/// Ring rows of every op (and of the level) that the strips of an axis of length `n` cut into
/// strips of `strip` rows need at scale `k`, and the rows each op computes in all (Σ of new).
pub(super) fn stream_summary(
    geo: &Geometry,
    graph: &Graph,
    k: usize,
    n: usize,
    strip: usize,
    level: usize,
) -> AxisSummary {
    let mut s = AxisSummary {
        max_q: 0,
        max_pyramid: 0,
        max_frame: [0; MAX_OPS],
        sum_len: [0; MAX_OPS],
    };
    let mut done = StreamDone::START;
    for (t0, t1) in super::pieces(n, strip) {
        let cur = geo.axis(graph, k, n, level, t0, t1);
        let step = geo.stream_step(graph, k, &cur, &mut done);
        s.max_q = s.max_q.max(cur.q.len());
        s.max_pyramid = s.max_pyramid.max(step.pyramid_resident.len());
        for i in 0..graph.ops().len() {
            s.sum_len[i] += step.new[i].len() as u64;
            s.max_frame[i] = s.max_frame[i].max(step.resident[i].len());
        }
    }
    s
}
