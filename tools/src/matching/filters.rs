//! The filters between the forward search and the output, each recording how many matches
//! it kept: minimum score, ratio test, forward-backward consistency, mutual nearest, the
//! parabola sub-pixel refinement of the survivors, and neighbour support.

use super::descriptor::{DescriptorElement, DescriptorMap};
use super::io::{Match, StageCount};
use super::search::Best;

/// A source point and its best match in B.
pub(crate) type Candidate<S> = ((usize, usize), Best<S>);

fn push(stages: &mut Vec<StageCount>, stage: String, remaining: usize) {
    stages.push(StageCount { stage, remaining });
}

/// Keeps matches whose score is at least `min_score`.
pub(crate) fn min_score<S: Copy>(
    survivors: &mut Vec<Candidate<S>>,
    min_score: f64,
    to_f64: fn(S) -> f64,
    stages: &mut Vec<StageCount>,
) {
    survivors.retain(|(_, best)| to_f64(best.score) >= min_score);
    push(stages, format!("score >= {min_score}"), survivors.len());
}

/// Ratio test: the best score must be positive and the best score outside its 3×3
/// neighbourhood at most `ratio · best`.
pub(crate) fn ratio<S: Copy>(
    survivors: &mut Vec<Candidate<S>>,
    ratio: f64,
    to_f64: fn(S) -> f64,
    stages: &mut Vec<StageCount>,
) {
    survivors.retain(|(_, best)| {
        let score = to_f64(best.score);
        score > 0.0
            && best
                .second_outside
                .is_none_or(|s| to_f64(s) <= ratio * score)
    });
    push(stages, format!("ratio <= {ratio}"), survivors.len());
}

/// Forward-backward consistency and the mutual check, given each survivor's backward match
/// `p'` in A: keep `p` if `‖u_b(q) + u_f(p)‖ = ‖p' − p‖ ≤ t`, and (mutual) if `p' = p`.
pub(crate) fn forward_backward<S: Copy>(
    survivors: Vec<Candidate<S>>,
    backward: &[Option<(usize, usize)>],
    fb_threshold: Option<f32>,
    mutual: bool,
    stages: &mut Vec<StageCount>,
) -> Vec<Candidate<S>> {
    let mut kept = Vec::with_capacity(survivors.len());
    let (mut fb_kept, mut mutual_kept) = (0usize, 0usize);
    for (candidate, back) in survivors.into_iter().zip(backward) {
        let ((x, y), _) = candidate;
        let Some((bx, by)) = *back else { continue };
        let dx = bx as f64 - x as f64;
        let dy = by as f64 - y as f64;
        if !fb_threshold.is_none_or(|t| (dx * dx + dy * dy).sqrt() <= f64::from(t)) {
            continue;
        }
        fb_kept += 1;
        if mutual && (bx, by) != (x, y) {
            continue;
        }
        mutual_kept += 1;
        kept.push(candidate);
    }
    if let Some(t) = fb_threshold {
        push(stages, format!("forward-backward <= {t} px"), fb_kept);
    }
    if mutual {
        push(stages, "mutual nearest".into(), mutual_kept);
    }
    kept
}

/// Parabola vertex offset in [−0.5, 0.5] through scores at −1, 0, +1 (0 the maximum).
pub(crate) fn parabola_offset(minus: f64, center: f64, plus: f64) -> f32 {
    let curvature = minus - 2.0 * center + plus;
    if curvature >= 0.0 {
        return 0.0;
    }
    (0.5 * (minus - plus) / curvature).clamp(-0.5, 0.5) as f32
}

/// Sub-pixel position of the best match `(bx, by)` (score `best`) of `descriptor` in
/// `target`: a parabola through the score and its two neighbours on each axis — on x only
/// when `along_y` is false (a row-only search of a rectified pair, whose matches lie on the
/// source row by construction).
pub(crate) fn refine<T: DescriptorElement>(
    descriptor: &[T],
    target: &DescriptorMap<T>,
    (bx, by): (usize, usize),
    best: f64,
    along_y: bool,
) -> (f32, f32) {
    let score_at =
        |x: usize, y: usize| T::score_to_f64(T::dot(descriptor, target.descriptor(x, y)));
    let dx = if bx > 0 && bx + 1 < target.width() {
        parabola_offset(score_at(bx - 1, by), best, score_at(bx + 1, by))
    } else {
        0.0
    };
    let dy = if along_y && by > 0 && by + 1 < target.height() {
        parabola_offset(score_at(bx, by - 1), best, score_at(bx, by + 1))
    } else {
        0.0
    };
    (bx as f32 + dx, by as f32 + dy)
}

/// How many neighbouring matches must agree with a match for it to stay
/// ([`neighbour_support`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SupportOptions {
    /// Agreeing neighbours needed, at least 1.
    pub min_neighbours: usize,
    /// Neighbours are the other matches whose source lies within this many pixels of the
    /// match's source on each axis (a `(2r + 1)²` square).
    pub radius: usize,
    /// A neighbour agrees when its displacement is within this many pixels (Euclidean) of the
    /// match's displacement.
    pub tolerance: f32,
}

/// Neighbour support: keep a match only if at least `min_neighbours` other matches within
/// `radius` px of its source move within `tolerance` px as it does.
///
/// True matches on one surface move alike and support each other; a wrong match — an
/// ambiguous texture, a false peak in an occlusion — rarely has a neighbour that erred the same
/// way. This is the local motion-coherence test of grid-based match filtering (Bian et al.,
/// "GMS", CVPR 2017) with displacements in place of cell pairs. Every match is judged against
/// the set that came in, so the result does not depend on the order of the matches.
pub fn neighbour_support(
    matches: Vec<Match>,
    support: &SupportOptions,
    stages: &mut Vec<StageCount>,
) -> Vec<Match> {
    let r = support.radius as i64;
    let tolerance2 = f64::from(support.tolerance) * f64::from(support.tolerance);
    // Sources are integer pixels of A; a sorted index finds each square's rows.
    let key = |m: &Match| (m.y as i64, m.x as i64);
    let mut order: Vec<usize> = (0..matches.len()).collect();
    order.sort_by_key(|&i| key(&matches[i]));
    let keys: Vec<(i64, i64)> = order.iter().map(|&i| key(&matches[i])).collect();
    let displacement = |m: &Match| {
        (
            f64::from(m.x2) - f64::from(m.x),
            f64::from(m.y2) - f64::from(m.y),
        )
    };
    let supported: Vec<bool> = matches
        .iter()
        .enumerate()
        .map(|(i, m)| {
            let (x, y) = (m.x as i64, m.y as i64);
            let (u, v) = displacement(m);
            let mut agreeing = 0usize;
            for ny in y - r..=y + r {
                let start = keys.partition_point(|&k| k < (ny, x - r));
                let end = keys.partition_point(|&k| k <= (ny, x + r));
                for &j in &order[start..end] {
                    if j == i {
                        continue;
                    }
                    let (nu, nv) = displacement(&matches[j]);
                    if (nu - u) * (nu - u) + (nv - v) * (nv - v) <= tolerance2 {
                        agreeing += 1;
                    }
                }
                if agreeing >= support.min_neighbours {
                    return true;
                }
            }
            false
        })
        .collect();
    let mut flags = supported.iter();
    let mut matches = matches;
    matches.retain(|_| *flags.next().expect("one flag per match"));
    push(
        stages,
        format!(
            "support >= {} within {} px",
            support.min_neighbours, support.radius
        ),
        matches.len(),
    );
    matches
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parabola_offsets() {
        assert_eq!(parabola_offset(1.0, 2.0, 1.0), 0.0);
        assert_eq!(parabola_offset(2.0, 2.0, 2.0), 0.0);
        // Symmetric around 0.25: f(t) = −(t − 0.25)², at −1, 0, 1.
        let f = |t: f64| -(t - 0.25) * (t - 0.25);
        assert!((parabola_offset(f(-1.0), f(0.0), f(1.0)) - 0.25).abs() < 1e-6);
        assert_eq!(parabola_offset(0.0, 1.0, 1.0), 0.5);
    }

    #[test]
    fn forward_backward_counts_both_stages() {
        let best = |x, y| Best {
            x,
            y,
            score: 1i32,
            second_outside: None,
        };
        let survivors = vec![
            ((0, 0), best(5, 5)),
            ((3, 0), best(6, 5)),
            ((9, 9), best(1, 1)),
        ];
        let backward = [Some((0, 0)), Some((1, 0)), None];
        let mut stages = Vec::new();
        let kept = forward_backward(survivors, &backward, Some(2.0), true, &mut stages);
        assert_eq!(kept.len(), 1);
        assert_eq!(stages[0].remaining, 2);
        assert_eq!(stages[1].remaining, 1);
    }

    fn moved(x: f32, y: f32, u: f32, v: f32) -> Match {
        Match {
            x,
            y,
            x2: x + u,
            y2: y + v,
            score: 1.0,
        }
    }

    #[test]
    fn neighbour_support_drops_the_isolated_outlier() {
        // A 5×5 grid (step 2) moving by (−10, 0) with sub-pixel noise, one match off by 7 px
        // in its middle and one far away on its own.
        let mut matches = Vec::new();
        for gy in 0..5 {
            for gx in 0..5 {
                let u = if (gx, gy) == (2, 2) {
                    -17.0
                } else {
                    -10.0 + 0.1 * gx as f32
                };
                matches.push(moved(2.0 * gx as f32, 2.0 * gy as f32, u, 0.0));
            }
        }
        matches.push(moved(40.0, 40.0, -10.0, 0.0));
        let options = SupportOptions {
            min_neighbours: 2,
            radius: 2,
            tolerance: 1.0,
        };
        let mut stages = Vec::new();
        let kept = neighbour_support(matches.clone(), &options, &mut stages);
        assert_eq!(kept.len(), 24);
        assert!(kept.iter().all(|m| (m.x2 - m.x + 10.0).abs() < 1.0));
        assert_eq!(stages[0].remaining, 24);
        // The order of the input does not change which matches stay.
        let mut reversed = matches;
        reversed.reverse();
        let mut kept_reversed = neighbour_support(reversed, &options, &mut stages);
        kept_reversed.reverse();
        assert_eq!(kept, kept_reversed);
    }
}
