//! Coarse-to-fine whole-image search: the best match of a descriptor over every pixel of a
//! target, found through a pyramid of pooled descriptor maps instead of by scoring every pixel.
//!
//! Level 0 is the map itself; level `l + 1` has one cell per 2×2 cells of level `l` (fewer at
//! the right and bottom edges), the normalised sum of their descriptors
//! ([`DescriptorElement::pool`]), so a level-`l` cell covers `2^l × 2^l` pixels and pixel
//! `(x, y)` lies in cell `(x >> l, y >> l)`. The top level is the first whose maps have at most
//! [`COARSE_CELLS`] cells ([`levels_for`]).
//!
//! For a source point `p`: at the top level, its cell is scored against every cell of the
//! target and the [`COARSEST_CANDIDATES`] best are kept; at each level below, its cell there is
//! scored against the children of its parent cell's candidates and [`MARGIN`] cells around them
//! (a cell's content moves across cell borders between the two pictures), keeping the
//! [`CANDIDATES`] best; at level 0, `p`'s own descriptor is scored against the pixels of those
//! windows, and the best (ties: first in row-major order, NUMERICS.md §10) is the match. Every
//! point scores a bounded number of candidates per level, so the cost is the top level's (a
//! constant) plus a few hundred inner products per point and level: linear in the number of
//! points, times the logarithm of the pixel count.
//!
//! It finds exhaustive search's match whenever that match lies in the windows; it can miss it
//! where the pooled descriptors of the right cell rank below [`CANDIDATES`] others (repetitive
//! or flat regions, strong foreshortening), which the mutual check then mostly removes: the
//! backward search goes down A's pyramid on its own, so a match survives only where both
//! paths agree. (Scoring the source itself in the backward search as well keeps 7 % more
//! matches than exhaustive search on a 12 MP pair, but 5.5 points of MMA@3 worse: the check
//! then trusts the forward search.) The ratio test's second best is taken over the candidates
//! scored at level 0 only.

use super::descriptor::{DescriptorElement, DescriptorMap};
use std::cmp::Ordering;

use super::search::{best_of, parallel_chunks, top_whole, Best};

/// Most cells of the top level: its exhaustive search costs `COARSE_CELLS² · C` multiply-adds
/// (about 17 G for C = 64: a second or two on one core).
pub const COARSE_CELLS: usize = 16_384;

/// Candidates kept per cell at the top level, where the pooled descriptors are the coarsest.
/// 32 rather than 16: with the v3 mid model (input normalisation) the right cell ranked below
/// 16 others at the top often enough on a foreshortened 12 MP pair to cost 1.5 points of MMA@3
/// against exhaustive search; 32 recovers it for about the same search time, since the top
/// level's search is the fixed cost and only the next level scores more (docs/RELIABILITY.md).
pub const COARSEST_CANDIDATES: usize = 32;

/// Candidates kept per cell at the levels below the top.
pub const CANDIDATES: usize = 16;

/// Cells searched on each side of a candidate's children, at every level.
pub const MARGIN: usize = 2;

/// Points handled per task of the parallel loops (small tasks balance the threads).
const TASK: usize = 256;

/// Cells of a `width × height` map at `level`.
pub fn cells((width, height): (usize, usize), level: usize) -> usize {
    (width.div_ceil(1 << level)) * (height.div_ceil(1 << level))
}

/// The number of pooled levels above full resolution for a source of size `a` and a target
/// of size `b`: the fewest that bring both to at most [`COARSE_CELLS`] cells (0 for small
/// pictures, whose search is then exhaustive).
pub fn levels_for(a: (usize, usize), b: (usize, usize)) -> usize {
    let mut level = 0;
    while cells(a, level).max(cells(b, level)) > COARSE_CELLS {
        level += 1;
    }
    level
}

/// One level up: each cell the pooled 2×2 cells below it.
fn pool2<T: DescriptorElement>(map: &DescriptorMap<T>, threads: usize) -> DescriptorMap<T> {
    let (width, height, channels) = (map.width.div_ceil(2), map.height.div_ceil(2), map.channels);
    let row_len = width * channels;
    let mut data: Vec<T> = map.data[..width * height * channels].to_vec();
    parallel_chunks(&mut data, row_len * 16, threads, |first, out| {
        let mut sums = Vec::new();
        let mut parts: Vec<&[T]> = Vec::with_capacity(4);
        for (i, cell) in out.chunks_exact_mut(channels).enumerate() {
            let index = first / channels + i;
            let (x, y) = (index % width, index / width);
            parts.clear();
            for yy in 2 * y..(2 * y + 2).min(map.height) {
                for xx in 2 * x..(2 * x + 2).min(map.width) {
                    parts.push(map.descriptor(xx, yy));
                }
            }
            T::pool(&parts, cell, &mut sums);
        }
    });
    DescriptorMap {
        width,
        height,
        channels,
        data,
    }
}

/// Levels 1 to `levels` of `map`'s pyramid.
pub(crate) fn pyramid<T: DescriptorElement>(
    map: &DescriptorMap<T>,
    levels: usize,
    threads: usize,
) -> Vec<DescriptorMap<T>> {
    let mut out: Vec<DescriptorMap<T>> = Vec::with_capacity(levels);
    for _ in 0..levels {
        let next = pool2(out.last().unwrap_or(map), threads);
        out.push(next);
    }
    out
}

/// The distinct level-`level` cells of `points`, in row-major order.
fn cells_of(points: &[(usize, usize)], level: usize) -> Vec<(usize, usize)> {
    let mut cells: Vec<(usize, usize)> = points
        .iter()
        .map(|&(x, y)| (y >> level, x >> level))
        .collect();
    cells.sort_unstable();
    cells.dedup();
    cells.into_iter().map(|(y, x)| (x, y)).collect()
}

fn find_cell(cells: &[(usize, usize)], (x, y): (usize, usize)) -> usize {
    cells
        .binary_search_by(|&(cx, cy)| (cy, cx).cmp(&(y, x)))
        .expect("every parent cell was searched")
}

/// The windows around the children of `parents` (indices into the level above,
/// `parent_width` cells wide) in a level of `fine` cells: `(x0, x1, y0, y1)`, inclusive.
fn windows(
    parents: &[usize],
    parent_width: usize,
    fine: (usize, usize),
    rects: &mut Vec<(usize, usize, usize, usize)>,
) {
    rects.clear();
    rects.extend(parents.iter().map(|&parent| {
        let (px, py) = (parent % parent_width, parent / parent_width);
        (
            (2 * px).saturating_sub(MARGIN),
            (2 * px + 1 + MARGIN).min(fine.0 - 1),
            (2 * py).saturating_sub(MARGIN),
            (2 * py + 1 + MARGIN).min(fine.1 - 1),
        )
    }));
}

/// Whether `(score, index)` ranks before `other`: the higher score, then the lower index
/// (the first in row-major order, NUMERICS.md §10), whatever order they are offered in.
#[inline(always)]
fn ranks_before<S: PartialOrd>(a: &(S, usize), b: &(S, usize)) -> bool {
    match a.0.partial_cmp(&b.0) {
        Some(Ordering::Greater) => true,
        Some(Ordering::Equal) => a.1 < b.1,
        _ => false,
    }
}

/// The `k` best pixels of the windows `rects` of `target` for `query`, best first; a pixel in
/// several windows is scored once.
#[inline(always)]
fn top_of_portable<T: DescriptorElement>(
    query: &[T],
    target: &DescriptorMap<T>,
    rects: &[(usize, usize, usize, usize)],
    k: usize,
) -> Vec<(T::Score, usize)> {
    let channels = target.channels;
    let mut top: Vec<(T::Score, usize)> = Vec::with_capacity(k + 1);
    for (r, &(x0, x1, y0, y1)) in rects.iter().enumerate() {
        let earlier = &rects[..r];
        for y in y0..=y1 {
            for x in x0..=x1 {
                if earlier
                    .iter()
                    .any(|&(a0, a1, b0, b1)| (a0..=a1).contains(&x) && (b0..=b1).contains(&y))
                {
                    continue;
                }
                let i = y * target.width + x;
                let item = (
                    T::dot(query, &target.data[i * channels..(i + 1) * channels]),
                    i,
                );
                if top.len() == k && !ranks_before(&item, &top[k - 1]) {
                    continue;
                }
                let at = top.partition_point(|t| ranks_before(t, &item));
                top.insert(at, item);
                top.truncate(k);
            }
        }
    }
    top
}

/// The same loop compiled for AVX2 (the same numbers: exact integer or fixed-order sums).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn top_of_avx2<T: DescriptorElement>(
    query: &[T],
    target: &DescriptorMap<T>,
    rects: &[(usize, usize, usize, usize)],
    k: usize,
) -> Vec<(T::Score, usize)> {
    top_of_portable(query, target, rects, k)
}

fn top_of<T: DescriptorElement>(
    query: &[T],
    target: &DescriptorMap<T>,
    rects: &[(usize, usize, usize, usize)],
    k: usize,
) -> Vec<(T::Score, usize)> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above).
        return unsafe { top_of_avx2(query, target, rects, k) };
    }
    top_of_portable(query, target, rects, k)
}

/// Best match in `target` of `source`'s descriptor at each of `points`, coarse to fine
/// (module docs); `source_levels` and `target_levels` are the two pyramids, of equal height
/// (none: exhaustive search). `progress` gets the number of points finished. The result does
/// not depend on `threads`.
pub(crate) fn search_coarse_to_fine<T: DescriptorElement>(
    (source, source_levels): (&DescriptorMap<T>, &[DescriptorMap<T>]),
    (target, target_levels): (&DescriptorMap<T>, &[DescriptorMap<T>]),
    points: &[(usize, usize)],
    want_second: bool,
    threads: usize,
    progress: &(dyn Fn(u64) + Sync),
) -> Vec<Best<T::Score>> {
    let levels = source_levels.len();
    assert_eq!(levels, target_levels.len(), "pyramids of equal height");
    let channels = source.channels;
    let Some(top) = levels.checked_sub(1) else {
        let queries = source.gather(points);
        return super::search::search_whole(&queries, target, want_second, threads, progress);
    };
    let mut cells = cells_of(points, levels);
    let queries = source_levels[top].gather(&cells);
    let index_of = |top: Vec<(T::Score, usize)>| top.into_iter().map(|(_, i)| i).collect();
    let mut candidates: Vec<Vec<usize>> = top_whole(
        &queries,
        &target_levels[top],
        COARSEST_CANDIDATES,
        threads,
        &|_| {},
    )
    .into_iter()
    .map(index_of)
    .collect();
    debug_assert_eq!(queries.len(), cells.len() * channels);
    for level in (1..levels).rev() {
        let finer = cells_of(points, level);
        let (src, tgt) = (&source_levels[level - 1], &target_levels[level - 1]);
        let parent_width = target_levels[level].width;
        let mut next: Vec<Vec<usize>> = vec![Vec::new(); finer.len()];
        parallel_chunks(&mut next, TASK, threads, |first, out| {
            let mut window = Vec::new();
            for (slot, &(x, y)) in out.iter_mut().zip(&finer[first..]) {
                let parent = find_cell(&cells, (x >> 1, y >> 1));
                windows(
                    &candidates[parent],
                    parent_width,
                    (tgt.width, tgt.height),
                    &mut window,
                );
                *slot = index_of(top_of(src.descriptor(x, y), tgt, &window, CANDIDATES));
            }
        });
        cells = finer;
        candidates = next;
    }
    let k = if want_second { 10 } else { 1 };
    let parent_width = target_levels[0].width;
    let mut results: Vec<Option<Best<T::Score>>> = vec![None; points.len()];
    parallel_chunks(&mut results, TASK, threads, |first, out| {
        let mut window = Vec::new();
        for (slot, &(x, y)) in out.iter_mut().zip(&points[first..]) {
            let parent = find_cell(&cells, (x >> 1, y >> 1));
            windows(
                &candidates[parent],
                parent_width,
                (target.width, target.height),
                &mut window,
            );
            let top = top_of(source.descriptor(x, y), target, &window, k);
            *slot = best_of(&top, target.width, want_second);
        }
        progress(out.len() as u64);
    });
    results
        .into_iter()
        .map(|r| r.expect("every window holds a pixel"))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matching::search::search_whole;

    /// A smooth random field of unit-ish descriptors: neighbouring pixels alike, far ones not,
    /// as real descriptor maps are (so pooling keeps them apart).
    fn smooth_map(width: usize, height: usize, channels: usize, seed: u64) -> DescriptorMap<i8> {
        let mut state = seed;
        let mut next = || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((state >> 33) as f64 / f64::from(1u32 << 31)) - 0.5
        };
        // Sum of random plane waves per channel.
        let waves: Vec<[f64; 4]> = (0..channels * 6)
            .map(|_| [next() * 1.2, next() * 1.2, next() * 6.3, next() + 0.6])
            .collect();
        let mut data = Vec::with_capacity(width * height * channels);
        for y in 0..height {
            for x in 0..width {
                let mut d: Vec<f64> = (0..channels)
                    .map(|c| {
                        waves[c * 6..c * 6 + 6]
                            .iter()
                            .map(|w| w[3] * (w[0] * x as f64 + w[1] * y as f64 + w[2]).sin())
                            .sum()
                    })
                    .collect();
                let norm = d.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-9);
                d.iter_mut().for_each(|v| *v *= 127.0 / norm);
                data.extend(d.iter().map(|&v| v.round() as i8));
            }
        }
        DescriptorMap::new(width, height, channels, data).unwrap()
    }

    #[test]
    fn levels_stop_at_the_coarse_budget() {
        assert_eq!(levels_for((128, 128), (64, 64)), 0);
        assert_eq!(levels_for((320, 240), (320, 240)), 2);
        assert_eq!(levels_for((4000, 3000), (4000, 3000)), 5);
        assert!(cells((4000, 3000), 5) <= COARSE_CELLS);
        assert_eq!(levels_for((1, 1_000_000), (1, 1)), 6);
    }

    #[test]
    fn pooling_covers_odd_edges() {
        let map = DescriptorMap::new(3, 1, 2, vec![10i8, 0, 0, 10, 5, 5]).unwrap();
        let up = pool2(&map, 1);
        assert_eq!((up.width, up.height), (2, 1));
        // (10, 10) normalised; the lone right cell (5, 5) too.
        assert_eq!(up.data, vec![90, 90, 90, 90]);
        let zero = DescriptorMap::new(1, 1, 2, vec![0i8, 0]).unwrap();
        assert_eq!(pool2(&zero, 1).data, vec![0, 0]);
    }

    #[test]
    fn coarse_to_fine_finds_a_shifted_copy_and_ignores_thread_count() {
        // B is A shifted by (23, −17): the exhaustive best of an interior point is mostly its
        // shift; coarse to fine (3 levels, 20×15 cells at the top) must agree with it.
        let (w, h, c) = (160, 120, 16);
        let big = smooth_map(w + 40, h + 40, c, 5);
        let crop = |x0: usize, y0: usize| {
            let mut data = Vec::with_capacity(w * h * c);
            for y in y0..y0 + h {
                for x in x0..x0 + w {
                    data.extend_from_slice(big.descriptor(x, y));
                }
            }
            DescriptorMap::new(w, h, c, data).unwrap()
        };
        let (a, b) = (crop(30, 5), crop(7, 22));
        let (pa, pb) = (pyramid(&a, 3, 1), pyramid(&b, 3, 1));
        assert_eq!((pa[2].width, pa[2].height), (20, 15));
        let points: Vec<(usize, usize)> = (0..h)
            .step_by(5)
            .flat_map(|y| (0..w).step_by(5).map(move |x| (x, y)))
            .collect();
        let queries = a.gather(&points);
        let exhaustive = search_whole(&queries, &b, false, 1, &|_| {});
        let first = search_coarse_to_fine((&a, &pa), (&b, &pb), &points, false, 1, &|_| {});
        let (mut interior, mut shifted, mut same) = (0, 0, 0);
        for ((&(x, y), e), f) in points.iter().zip(&exhaustive).zip(&first) {
            if x + 23 < w && y >= 17 {
                interior += 1;
                shifted += usize::from((e.x, e.y) == (x + 23, y - 17));
                same += usize::from((e.x, e.y, e.score) == (f.x, f.y, f.score));
            }
        }
        // Points whose scene is outside B have an arbitrary exhaustive best, which the
        // windows need not contain (the mutual check drops such matches).
        assert_eq!(shifted, interior);
        assert!(same * 100 >= interior * 97, "{same} of {interior}");
        for threads in [2, 3] {
            let again =
                search_coarse_to_fine((&a, &pa), (&b, &pb), &points, true, threads, &|_| {});
            let plain: Vec<_> = again.iter().map(|b| (b.x, b.y, b.score)).collect();
            let one: Vec<_> = first.iter().map(|b| (b.x, b.y, b.score)).collect();
            assert_eq!(plain, one, "threads {threads}");
            assert_eq!(pyramid(&a, 3, threads), pa);
        }
    }

    #[test]
    fn no_levels_is_exhaustive_search() {
        let a = smooth_map(20, 10, 8, 1);
        let b = smooth_map(15, 12, 8, 2);
        let points = [(0, 0), (19, 9), (7, 3)];
        let queries = a.gather(&points);
        assert_eq!(
            search_coarse_to_fine((&a, &[]), (&b, &[]), &points, true, 2, &|_| {}),
            search_whole(&queries, &b, true, 1, &|_| {})
        );
    }
}
