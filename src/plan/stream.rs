//! The streamed schedule's rows ([`super::Schedule::Rows`]): per strip of a band, the waves of
//! rows every op computes anew and the window its ring must hold in each.

use crate::graph::{Graph, Input, Net, OpKind, MAX_OPS};

use super::{conv_reads, resample_reads, AxisRegions, AxisSummary, Geometry, Interval};

/// The rows one wave of a strip of a streamed band ([`Schedule::Rows`](super::Schedule::Rows))
/// computes at one scale, and the window of rows each op's ring must hold while it runs: from the
/// first row any consumer still reads to the op's last computed row. The same waves size the rings
/// (the plan) and place them (the run), so the two cannot disagree.
///
/// The level has no such window: its rows are cheap to make again from the caller's image, so
/// each op that reads the level keeps its own window of only the rows one of its rows reads
/// ([`reads`]), refilled as it advances. Holding the level for its slowest reader cost
/// the MCU model 32 KB of its 365 KB at 160×120 (scale 0's level held 39 rows: the `full`
/// path reads it 30 rows behind the encoder).
#[derive(Debug, Clone, Copy)]
pub(crate) struct StreamStep {
    pub new: [Interval; MAX_OPS],
    pub resident: [Interval; MAX_OPS],
}

impl StreamStep {
    pub const NONE: StreamStep = StreamStep {
        new: [Interval { start: 0, end: 0 }; MAX_OPS],
        resident: [Interval { start: 0, end: 0 }; MAX_OPS],
    };
}

/// What a band has computed so far at one scale: the end of every op's rows and the level's
/// (the pace at which the level's readers may go), the first row of each op that a consumer
/// still reads (as of the last wave), and, for each op that reads the level, the end of the
/// level rows its window holds (the run's).
///
/// Rows in u32 (every row index is below 2¹⁶, [`crate::image::MAX_DIMENSION`] being 16384): a
/// run holds one per scale, and in usize they were 6 KiB of a streamed run's stack on 64-bit
/// hosts (issue 41's bound).
#[derive(Debug, Clone, Copy)]
pub(crate) struct StreamDone {
    pub ops: Rows,
    pub pyramid: usize,
    low: Rows,
    pub level_end: Rows,
}

impl StreamDone {
    pub const START: StreamDone = StreamDone {
        ops: Rows([0; MAX_OPS]),
        pyramid: 0,
        low: Rows([0; MAX_OPS]),
        level_end: Rows([0; MAX_OPS]),
    };
}

/// A row index per op ([`StreamDone`]).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Rows([u32; MAX_OPS]);

impl Rows {
    /// Op `i`'s row (0 past the ops).
    #[inline]
    pub fn get(&self, i: usize) -> usize {
        self.0.get(i).map_or(0, |&r| r as usize)
    }

    /// Sets op `i`'s row to `r` (rows past u32 cannot occur: they are below 2¹⁶).
    #[inline]
    pub fn set(&mut self, i: usize, r: usize) {
        if let Some(slot) = self.0.get_mut(i) {
            *slot = u32::try_from(r).unwrap_or(u32::MAX);
        }
    }
}

/// What every wave of one strip reads and none changes: the graph, the scale `k` and the
/// strip's needs `cur` ([`Geometry::axis`] on y).
#[derive(Clone, Copy)]
struct StripNeeds<'a> {
    graph: &'a Graph,
    k: usize,
    cur: &'a AxisRegions,
}

impl Geometry {
    /// Runs one strip whose needs are `cur` (its [`Geometry::axis`] on y) in waves, calling
    /// `wave` with each; `done` is advanced past it. Returns the windows after the last wave
    /// (what the strip's fusion and softmax read from F and the head).
    ///
    /// A wave computes at most one new row of the level and of every op, in graph order, each
    /// as soon as its inputs hold the rows it reads and the strip needs it (a projection that
    /// [runs ahead](Graph::runs_ahead): as soon as its input holds them). Why waves: computing a strip's new rows op
    /// by op made the first strip of a band compute the whole lookahead of the deepest path at
    /// once, and every ring was sized for it (the MCU model's e0 ring held 21 rows where 4 do);
    /// row by row, a ring holds what its consumers still read. Which op computes which row
    /// does not change the values.
    pub fn stream_strip<E>(
        &self,
        graph: &Graph,
        k: usize,
        cur: &AxisRegions,
        done: &mut StreamDone,
        step: &mut StreamStep,
        mut wave: impl FnMut(&StreamStep) -> Result<(), E>,
    ) -> Result<(), E> {
        let ops = graph.ops();
        let needs = StripNeeds { graph, k, cur };
        loop {
            let mut any = false;
            // The level advances one row a wave, as if it were computed: that paces its
            // readers (the run makes their rows when they read them).
            let next = done.pyramid.max(cur.pyramid.start);
            if next < cur.pyramid.end {
                done.pyramid = next + 1;
                any = true;
            }
            for (i, op) in ops.iter().enumerate() {
                step.new[i] = Interval::default();
                if !self.runs(op.net, k) {
                    continue;
                }
                let r = done.ops.get(i).max(cur.ops[i].start);
                // A projection that runs ahead may compute past this strip's needs, up to its map
                // ([`Graph::runs_ahead`]).
                let end = if graph.runs_ahead(i) {
                    cur.maps[i]
                } else {
                    cur.ops[i].end
                };
                if r >= end {
                    continue;
                }
                let have = match op.input {
                    Input::Op(j) => done.ops.get(j),
                    Input::Level => done.pyramid,
                };
                let ready = reads(cur, op, i, r).end <= have
                    && op.second().is_none_or(|b| done.ops.get(b) > r)
                    && (op.input != Input::Level
                        || graph
                            .on_demand(i)
                            .is_none_or(|c| pulled(needs, done, i, c, r)));
                if ready {
                    step.new[i] = Interval {
                        start: r,
                        end: r + 1,
                    };
                    done.ops.set(i, r + 1);
                    any = true;
                }
            }
            self.windows(needs, done, step);
            if !any {
                return Ok(());
            }
            wave(step)?;
        }
    }

    /// `step`'s resident windows after a wave: from the first row any consumer reads, in this
    /// wave (`done`'s lows from the last one) or a later one (the lows now), to the last
    /// computed row; `done`'s lows become the ones now. (The level's readers keep their own
    /// windows: [`reads`].)
    fn windows(&self, needs: StripNeeds<'_>, done: &mut StreamDone, step: &mut StreamStep) {
        let StripNeeds { graph, k, cur } = needs;
        let ops = graph.ops();
        let mut low = [usize::MAX; MAX_OPS];
        for (c, op) in ops.iter().enumerate() {
            if !self.runs(op.net, k) {
                continue;
            }
            let r = done.ops.get(c).max(cur.ops[c].start);
            if r >= cur.maps[c] {
                continue;
            }
            if let Input::Op(j) = op.input {
                low[j] = low[j].min(reads(cur, op, c, r).start);
            }
            if let Some(b) = op.second() {
                low[b] = low[b].min(r);
            }
        }
        let f = graph.features();
        if !cur.q.is_empty() {
            low[f] = low[f].min(cur.q.start);
        }
        if let Some(h) = graph.head().filter(|_| self.runs(Net::Attention, k)) {
            if !cur.ops[h].is_empty() {
                low[h] = low[h].min(cur.ops[h].start);
            }
        }
        let window = |earlier: usize, now: usize, end: usize| Interval {
            start: earlier.min(now).min(end),
            end,
        };
        for (i, op) in ops.iter().enumerate() {
            if self.runs(op.net, k) {
                step.resident[i] = window(done.low.get(i), low[i], done.ops.get(i));
                done.low.set(i, low[i].min(done.ops.get(i)));
            }
        }
    }
}

/// Whether on-demand op `i`'s consumer `c` ([`Graph::on_demand`]) is about to read its row `r`:
/// the consumer's next row reads it and the consumer's other input is ready for that row.
fn pulled(needs: StripNeeds<'_>, done: &StreamDone, i: usize, c: usize, r: usize) -> bool {
    let StripNeeds { graph, cur, .. } = needs;
    let Some(op) = graph.ops().get(c) else {
        return true;
    };
    let next = done.ops.get(c).max(cur.ops[c].start);
    let main = reads(cur, op, c, next);
    match op.input {
        // `i` is the main input: the second (if any) holds row `next`.
        Input::Op(j) if j == i => {
            r < main.end && op.second().is_none_or(|b| done.ops.get(b) > next)
        }
        // `i` is the second input: the main input holds what row `next` reads.
        Input::Op(j) => r <= next && main.end <= done.ops.get(j),
        Input::Level => r <= next && main.end <= done.pyramid,
    }
}

/// The rows of its input op `c` reads for its row `r`: a conv's through its taps and stride,
/// an up-sampling's through its resampling taps, anything else's row `r`. For a reader of the
/// level, the window its copy of the level must hold for that row.
pub(crate) fn reads(cur: &AxisRegions, op: &crate::graph::Op, c: usize, r: usize) -> Interval {
    let row = Interval {
        start: r,
        end: r + 1,
    };
    let input = cur.input_map(op);
    match op.kind {
        OpKind::Conv { kernel, stride, .. } => conv_reads(row, kernel, stride, input),
        OpKind::Upsample { .. } => resample_reads(r, r + 1, input, cur.maps[c]),
        _ => row,
    }
}

/// Ring rows of every op that the strips of an axis of length `n` cut into strips of `strip`
/// rows need at scale `k`, the rows each op computes in all (Σ of new), and the level window
/// of each op that reads the level (`level_windows`; `max_pyramid` is their sum).
pub(super) fn stream_summary(
    geo: &Geometry,
    graph: &Graph,
    k: usize,
    n: usize,
    strip: usize,
    level: usize,
) -> AxisSummary {
    let mut s = AxisSummary::ZERO;
    let mut done = StreamDone::START;
    let mut step = StreamStep::NONE;
    for (t0, t1) in super::pieces(n, strip) {
        let cur = geo.axis(graph, k, n, level, t0, t1);
        s.max_q = s.max_q.max(cur.q.len());
        let mut take = |step: &StreamStep| {
            for (i, op) in graph.ops().iter().enumerate() {
                s.sum_len[i] += step.new[i].len() as u64;
                s.max_frame[i] = s.max_frame[i].max(step.resident[i].len());
                if op.input == Input::Level {
                    for r in step.new[i].start..step.new[i].end {
                        let rows = reads(&cur, op, i, r).len();
                        s.level_windows[i] = s.level_windows[i].max(rows);
                    }
                }
            }
            Ok::<(), core::convert::Infallible>(())
        };
        let Ok(()) = geo.stream_strip(graph, k, &cur, &mut done, &mut step, &mut take);
        // The windows after the last wave: what the fusion and softmax read.
        let Ok(()) = take(&step);
    }
    s.max_pyramid = s.level_windows.iter().sum();
    s
}
