//! Nearest-neighbour search of one descriptor in a target map: over a window around a pixel
//! (`search_window`), or over every pixel of the target (`search_whole`, chunked, threaded
//! and vectorised). Both follow NUMERICS.md §10: the highest score wins, ties go to the first
//! candidate in row-major order.

use std::cmp::Ordering;
use std::sync::Mutex;

use super::descriptor::{DescriptorElement, DescriptorMap};

/// The outcome of one search.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Best<S> {
    pub(crate) x: usize,
    pub(crate) y: usize,
    pub(crate) score: S,
    /// Best score outside the 3×3 neighbourhood of the best (for the ratio test).
    pub(crate) second_outside: Option<S>,
}

/// Clipped window bounds `[c − r, c + r] ∩ [0, n)`, or `None` if empty.
pub(crate) fn window_range(center: usize, radius: usize, n: usize) -> Option<(usize, usize)> {
    let lo = center.saturating_sub(radius);
    let hi = center.saturating_add(radius).min(n.checked_sub(1)?);
    (lo <= hi).then_some((lo, hi))
}

/// Best match of `descriptor` over the window around `(cx, cy)` in `target`; the window is
/// clipped to the target, which may be of another size than the source.
pub(crate) fn search_window<T: DescriptorElement>(
    descriptor: &[T],
    target: &DescriptorMap<T>,
    (cx, cy): (usize, usize),
    (radius, radius_y): (usize, usize),
    want_second: bool,
    scores: &mut Vec<T::Score>,
) -> Option<Best<T::Score>> {
    let (x0, x1) = window_range(cx, radius, target.width)?;
    let (y0, y1) = window_range(cy, radius_y, target.height)?;
    let window_width = x1 - x0 + 1;
    scores.clear();
    let mut best: Option<(usize, usize, T::Score)> = None;
    for y in y0..=y1 {
        let row = &target.data[(y * target.width + x0) * target.channels
            ..(y * target.width + x1 + 1) * target.channels];
        for (i, candidate) in row.chunks_exact(target.channels).enumerate() {
            let score = T::dot(descriptor, candidate);
            if want_second {
                scores.push(score);
            }
            // Strictly greater: ties keep the first candidate in row-major order.
            if best.is_none_or(|(_, _, b)| score > b) {
                best = Some((x0 + i, y, score));
            }
        }
    }
    let (bx, by, score) = best?;
    let second_outside = if want_second {
        let mut second: Option<T::Score> = None;
        for (i, &s) in scores.iter().enumerate() {
            let (x, y) = (x0 + i % window_width, y0 + i / window_width);
            if x.abs_diff(bx) <= 1 && y.abs_diff(by) <= 1 {
                continue;
            }
            if second.is_none_or(|b| s > b) {
                second = Some(s);
            }
        }
        second
    } else {
        None
    };
    Some(Best {
        x: bx,
        y: by,
        score,
        second_outside,
    })
}

/// The `k` best `(score, index)` seen so far, best first; equal scores keep the order they were
/// offered in, so with indices offered in increasing order the first is NUMERICS.md §10's best.
///
/// With `k = 10` the best score outside the best's 3×3 neighbourhood is exactly recoverable:
/// at most 9 of the 10 lie inside it.
pub(crate) struct TopK<S> {
    k: usize,
    pub(crate) items: Vec<(S, usize)>,
}

impl<S: Copy + PartialOrd> TopK<S> {
    pub(crate) fn new(k: usize) -> Self {
        TopK {
            k,
            items: Vec::with_capacity(k + 1),
        }
    }

    #[inline(always)]
    pub(crate) fn offer(&mut self, score: S, index: usize) {
        if self.items.len() == self.k {
            if score.partial_cmp(&self.items[self.k - 1].0) != Some(Ordering::Greater) {
                return;
            }
            self.items.pop();
        }
        let at = self
            .items
            .partition_point(|&(s, _)| s.partial_cmp(&score) != Some(Ordering::Less));
        self.items.insert(at, (score, index));
    }
}

/// Queries scored against one target chunk before moving to the next, and the chunk size in
/// bytes: a chunk stays in the L1 cache while every query of a block reads it.
const QUERY_BLOCK: usize = 32;
const CHUNK_BYTES: usize = 16 * 1024;

/// Scores every query of a block against one chunk of targets (`base` = index of the chunk's
/// first target). The inner loop is a fixed-order dot product the compiler vectorises.
#[inline(always)]
fn scan_chunk<T: DescriptorElement>(
    queries: &[T],
    chunk: &[T],
    channels: usize,
    base: usize,
    tops: &mut [TopK<T::Score>],
) {
    for (query, top) in queries.chunks_exact(channels).zip(tops.iter_mut()) {
        for (j, candidate) in chunk.chunks_exact(channels).enumerate() {
            top.offer(T::dot(query, candidate), base + j);
        }
    }
}

fn scan_block_portable<T: DescriptorElement>(
    queries: &[T],
    target: &[T],
    channels: usize,
    chunk_len: usize,
    tops: &mut [TopK<T::Score>],
) {
    for (c, chunk) in target.chunks(chunk_len * channels).enumerate() {
        scan_chunk(queries, chunk, channels, c * chunk_len, tops);
    }
}

/// The same loop compiled for AVX2 (run-time dispatch; the result is the same numbers).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn scan_block_avx2<T: DescriptorElement>(
    queries: &[T],
    target: &[T],
    channels: usize,
    chunk_len: usize,
    tops: &mut [TopK<T::Score>],
) {
    for (c, chunk) in target.chunks(chunk_len * channels).enumerate() {
        scan_chunk(queries, chunk, channels, c * chunk_len, tops);
    }
}

/// Most 16-channel blocks the AVX2 int8 kernel holds in registers (C ≤ 256, FORMAT.md §2).
#[cfg(target_arch = "x86_64")]
const MAX_BLOCKS: usize = 16;

/// The int8 kernel for C a multiple of 16 (≤ 256): each query widened to i16 once per chunk,
/// `vpmaddwd` against four targets at a time, the four sums reduced together. Exact i32
/// inner products, so the same scores as [`DescriptorElement::dot`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn scan_block_i8_avx2<S: Copy + PartialOrd>(
    queries: &[i8],
    target: &[i8],
    channels: usize,
    chunk_len: usize,
    tops: &mut [TopK<S>],
    convert: fn(i32) -> S,
) {
    use std::arch::x86_64::*;
    let blocks = channels / 16;
    debug_assert!(channels.is_multiple_of(16) && blocks <= MAX_BLOCKS);
    let widen = |p: &[i8]| {
        // SAFETY: `p` holds at least 16 values (callers slice 16-value blocks).
        _mm256_cvtepi8_epi16(unsafe { _mm_loadu_si128(p.as_ptr().cast()) })
    };
    for (c, chunk) in target.chunks(chunk_len * channels).enumerate() {
        let base = c * chunk_len;
        let n = chunk.len() / channels;
        for (query, top) in queries.chunks_exact(channels).zip(tops.iter_mut()) {
            let mut q = [_mm256_setzero_si256(); MAX_BLOCKS];
            for (b, lane) in q.iter_mut().enumerate().take(blocks) {
                *lane = widen(&query[16 * b..]);
            }
            let mut j = 0;
            while j + 4 <= n {
                let mut sums = [_mm256_setzero_si256(); 4];
                for (t, sum) in sums.iter_mut().enumerate() {
                    let candidate = &chunk[(j + t) * channels..(j + t + 1) * channels];
                    for (b, &lane) in q.iter().enumerate().take(blocks) {
                        let products = _mm256_madd_epi16(lane, widen(&candidate[16 * b..]));
                        *sum = _mm256_add_epi32(*sum, products);
                    }
                }
                let h01 = _mm256_hadd_epi32(sums[0], sums[1]);
                let h23 = _mm256_hadd_epi32(sums[2], sums[3]);
                let h = _mm256_hadd_epi32(h01, h23);
                let four = _mm_add_epi32(_mm256_castsi256_si128(h), _mm256_extracti128_si256(h, 1));
                let mut scores = [0i32; 4];
                // SAFETY: `scores` is 16 bytes.
                unsafe { _mm_storeu_si128(scores.as_mut_ptr().cast(), four) };
                for (t, &score) in scores.iter().enumerate() {
                    top.offer(convert(score), base + j + t);
                }
                j += 4;
            }
            for (t, candidate) in chunk.chunks_exact(channels).enumerate().skip(j) {
                top.offer(convert(i8::dot(query, candidate)), base + t);
            }
        }
    }
}

fn scan_block<T: DescriptorElement>(
    queries: &[T],
    target: &[T],
    channels: usize,
    chunk_len: usize,
    tops: &mut [TopK<T::Score>],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        if let (Some(q), Some(t)) = (T::as_i8(queries), T::as_i8(target)) {
            if channels.is_multiple_of(16) && channels / 16 <= MAX_BLOCKS {
                // SAFETY: the CPU supports AVX2 (checked just above).
                unsafe { scan_block_i8_avx2(q, t, channels, chunk_len, tops, T::score_from_i32) };
                return;
            }
        }
        // SAFETY: the CPU supports AVX2 (checked just above).
        unsafe { scan_block_avx2(queries, target, channels, chunk_len, tops) };
        return;
    }
    scan_block_portable(queries, target, channels, chunk_len, tops);
}

/// The number of worker threads for `threads` (0 = every core).
pub(crate) fn thread_count(threads: usize) -> usize {
    if threads > 0 {
        threads
    } else {
        std::thread::available_parallelism().map_or(1, usize::from)
    }
}

/// Runs `work(first, chunk)` over `out` cut into chunks of `chunk_len` items (`first`: the
/// index of the chunk's first item) on `threads` threads (0 = all cores). Each item is computed
/// by one call whatever the thread count, so the result does not depend on it.
pub(crate) fn parallel_chunks<R: Send>(
    out: &mut [R],
    chunk_len: usize,
    threads: usize,
    work: impl Fn(usize, &mut [R]) + Sync,
) {
    let chunk_len = chunk_len.max(1);
    let workers = thread_count(threads)
        .min(out.len().div_ceil(chunk_len))
        .max(1);
    let work_queue = Mutex::new(out.chunks_mut(chunk_len).enumerate());
    std::thread::scope(|scope| {
        for _ in 0..workers {
            scope.spawn(|| loop {
                let next = work_queue.lock().map(|mut w| w.next()).unwrap_or(None);
                let Some((c, chunk)) = next else { break };
                work(c * chunk_len, chunk);
            });
        }
    });
}

/// The `k` best `(score, index into target)` of every query (`queries`: `n × C` values) over
/// every pixel of `target`, best first, on `threads` threads (0 = all cores); the same for every
/// thread count. `progress` gets the number of queries finished (from any thread).
pub(crate) fn top_whole<T: DescriptorElement>(
    queries: &[T],
    target: &DescriptorMap<T>,
    k: usize,
    threads: usize,
    progress: &(dyn Fn(u64) + Sync),
) -> Vec<Vec<(T::Score, usize)>> {
    let channels = target.channels;
    let count = queries.len() / channels;
    let chunk_len = (CHUNK_BYTES / (channels * std::mem::size_of::<T>())).max(16);
    let mut results: Vec<Vec<(T::Score, usize)>> = vec![Vec::new(); count];
    parallel_chunks(&mut results, QUERY_BLOCK, threads, |first, out| {
        let block = &queries[first * channels..(first + out.len()) * channels];
        let mut tops: Vec<TopK<T::Score>> = (0..out.len()).map(|_| TopK::new(k)).collect();
        scan_block(block, &target.data, channels, chunk_len, &mut tops);
        for (slot, top) in out.iter_mut().zip(tops) {
            *slot = top.items;
        }
        progress(out.len() as u64);
    });
    results
}

/// Best match of every query (`queries`: `n × C` values, one descriptor after the other) over
/// every pixel of `target`, on `threads` threads (0 = all cores). The result does not depend on
/// the thread count. `progress` gets the number of queries finished (from any thread).
pub(crate) fn search_whole<T: DescriptorElement>(
    queries: &[T],
    target: &DescriptorMap<T>,
    want_second: bool,
    threads: usize,
    progress: &(dyn Fn(u64) + Sync),
) -> Vec<Best<T::Score>> {
    let k = if want_second { 10 } else { 1 };
    top_whole(queries, target, k, threads, progress)
        .iter()
        .map(|top| best_of(top, target.width, want_second).expect("a target has pixels"))
        .collect()
}

/// The best of `top` (best first) as a [`Best`] in a target `width` pixels wide, with the best
/// score outside its 3×3 neighbourhood when `want_second`.
pub(crate) fn best_of<S: Copy + PartialOrd>(
    top: &[(S, usize)],
    width: usize,
    want_second: bool,
) -> Option<Best<S>> {
    let &(score, index) = top.first()?;
    let (x, y) = (index % width, index / width);
    let second_outside = want_second
        .then(|| {
            top.iter().find_map(|&(s, i)| {
                let (sx, sy) = (i % width, i / width);
                (sx.abs_diff(x) > 1 || sy.abs_diff(y) > 1).then_some(s)
            })
        })
        .flatten();
    Some(Best {
        x,
        y,
        score,
        second_outside,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ties_go_to_first_candidate_in_row_major_order() {
        let a = DescriptorMap::new(1, 1, 1, vec![1i8]).unwrap();
        let b = DescriptorMap::new(3, 3, 1, vec![0, 5, 0, 5, 0, 5, 0, 5, 0]).unwrap();
        let mut scores = Vec::new();
        let best =
            search_window(a.descriptor(0, 0), &b, (1, 1), (1, 1), false, &mut scores).unwrap();
        assert_eq!((best.x, best.y, best.score), (1, 0, 5));
        let whole = search_whole(a.data(), &b, true, 1, &|_| {});
        assert_eq!((whole[0].x, whole[0].y, whole[0].score), (1, 0, 5));
        // Outside the 3×3 around (1, 0): (1, 2) with 5.
        assert_eq!(whole[0].second_outside, Some(5));
    }

    #[test]
    fn window_is_clipped_to_the_image() {
        assert_eq!(window_range(1, 3, 10), Some((0, 4)));
        assert_eq!(window_range(8, 3, 10), Some((5, 9)));
        assert_eq!(window_range(12, 1, 10), None);
        assert_eq!(window_range(0, 0, 0), None);
    }

    /// Pseudo-random int8 map.
    fn random_map(width: usize, height: usize, channels: usize, seed: u32) -> DescriptorMap<i8> {
        let mut state = seed;
        let data = (0..width * height * channels)
            .map(|_| {
                state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                // Coarse values make ties common.
                ((state >> 24) as i8) / 32
            })
            .collect();
        DescriptorMap::new(width, height, channels, data).unwrap()
    }

    #[test]
    fn whole_image_search_equals_brute_force_for_every_thread_count() {
        let target = random_map(37, 23, 7, 1);
        let queries = random_map(19, 11, 7, 2);
        let brute: Vec<Best<i32>> = queries
            .data()
            .chunks_exact(7)
            .map(|q| {
                let mut scores = Vec::new();
                search_window(
                    q,
                    &target,
                    (0, 0),
                    (usize::MAX, usize::MAX),
                    true,
                    &mut scores,
                )
                .unwrap()
            })
            .collect();
        for threads in [1, 2, 3, 8] {
            let whole = search_whole(queries.data(), &target, true, threads, &|_| {});
            assert_eq!(whole, brute, "threads {threads}");
        }
        let plain = search_whole(queries.data(), &target, false, 0, &|_| {});
        for (p, b) in plain.iter().zip(&brute) {
            assert_eq!(
                (p.x, p.y, p.score, p.second_outside),
                (b.x, b.y, b.score, None)
            );
        }
    }

    #[test]
    fn portable_and_dispatched_kernels_agree() {
        type Kernel = fn(&[i8], &[i8], usize, usize, &mut [TopK<i32>]);
        for channels in [16, 32, 48, 7] {
            let target = random_map(41, 30, channels, 3);
            // Full-range values, −128 included.
            let queries = DescriptorMap::new(
                8,
                4,
                channels,
                (0..32 * channels)
                    .map(|i| (i * 37 % 256) as u8 as i8)
                    .collect(),
            )
            .unwrap();
            let run = |f: Kernel| {
                let mut tops: Vec<TopK<i32>> = (0..32).map(|_| TopK::new(10)).collect();
                f(queries.data(), target.data(), channels, 101, &mut tops);
                tops.into_iter().map(|t| t.items).collect::<Vec<_>>()
            };
            assert_eq!(run(scan_block_portable), run(scan_block), "C = {channels}");
        }
    }
}
