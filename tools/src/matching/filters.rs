//! The filters between the forward search and the output, each recording how many matches
//! it kept: minimum score, ratio test, forward-backward consistency, mutual nearest, and the
//! parabola sub-pixel refinement of the survivors.

use super::descriptor::{DescriptorElement, DescriptorMap};
use super::io::StageCount;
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
}
