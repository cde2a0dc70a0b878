//! Tests of the whole pipeline ([`super::match_points`]).

use super::*;

/// A map whose descriptor at (x, y) is a pseudo-random ±60 vector of the scene point
/// `(x, y) − shift`, so the best match of a pixel in a shifted copy is the shifted pixel.
pub(crate) fn coded_map(width: usize, height: usize, shift: (i64, i64)) -> DescriptorMap<i8> {
    let channels = 32;
    let mut data = Vec::with_capacity(width * height * channels);
    for y in 0..height {
        for x in 0..width {
            let sx = x as i64 - shift.0;
            let sy = y as i64 - shift.1;
            let mut state = ((sx as u64) << 32) ^ (sy as u64 & 0xFFFF_FFFF);
            for _ in 0..channels {
                // splitmix64: a fixed, portable pseudo-random sequence per scene point.
                state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
                let mut z = state;
                z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
                z ^= z >> 31;
                data.push(if z >> 63 == 0 { 60 } else { -60 });
            }
        }
    }
    DescriptorMap::new(width, height, channels, data).unwrap()
}

#[test]
fn zero_vertical_radius_searches_the_row_only() {
    let a = DescriptorMap::new(3, 3, 1, vec![1i8; 9]).unwrap();
    let b = DescriptorMap::new(3, 3, 1, vec![0, 9, 0, 1, 2, 3, 0, 9, 0]).unwrap();
    let options = MatchOptions {
        radius: 1,
        radius_y: Some(0),
        fb_threshold: None,
        subpixel: false,
        ..MatchOptions::default()
    };
    let result = match_points(&a, &b, &[(1, 1)], &options, &|_| {}).unwrap();
    assert_eq!((result.matches[0].x2, result.matches[0].y2), (2.0, 1.0));
    let square = MatchOptions {
        radius_y: None,
        ..options
    };
    let result = match_points(&a, &b, &[(1, 1)], &square, &|_| {}).unwrap();
    assert_eq!((result.matches[0].x2, result.matches[0].y2), (1.0, 0.0));
}

#[test]
fn shifted_copy_is_recovered_exactly() {
    let a = coded_map(24, 20, (0, 0));
    let b = coded_map(24, 20, (3, -2));
    let points = grid_points(24, 20, 4).unwrap();
    let options = MatchOptions {
        radius: 5,
        subpixel: false,
        mutual: true,
        ..MatchOptions::default()
    };
    let result = match_points(&a, &b, &points, &options, &|_| {}).unwrap();
    assert_eq!(result.stages[0].remaining, points.len());
    // Every point whose true match is inside B is recovered exactly.
    let inside = |x: f32, y: f32| x + 3.0 < 24.0 && y >= 2.0;
    let exact = |m: &Match| (m.x2 - m.x, m.y2 - m.y) == (3.0, -2.0);
    for &(x, y) in &points {
        if inside(x as f32, y as f32) {
            let m = result
                .matches
                .iter()
                .find(|m| (m.x, m.y) == (x as f32, y as f32));
            assert!(m.is_some_and(exact), "({x}, {y}): {m:?}");
        }
    }
    // A point whose true match leaves B finds a wrong one; the mutual check removes it
    // unless that wrong target's own true source is outside A as well (so nothing in A
    // beats the point).
    for m in result.matches.iter().filter(|m| !exact(m)) {
        let source_of_target_inside_a = m.x2 - 3.0 >= 0.0 && m.y2 + 2.0 < 20.0;
        assert!(!inside(m.x, m.y) && !source_of_target_inside_a, "{m:?}");
    }
}

/// B is a 40×31 crop-and-shift of a larger scene, A a 24×20 one: the window search clips to
/// B, and the whole-image search finds the true match however far it is.
#[test]
fn maps_of_different_sizes_and_whole_image_search() {
    let a = coded_map(24, 20, (0, 0));
    let b = coded_map(40, 31, (13, 9));
    let points = grid_points(24, 20, 3).unwrap();
    let exact = |m: &Match| (m.x2 - m.x, m.y2 - m.y) == (13.0, 9.0);
    let window = MatchOptions {
        radius: 14,
        subpixel: false,
        mutual: true,
        ..MatchOptions::default()
    };
    let result = match_points(&a, &b, &points, &window, &|_| {}).unwrap();
    // Every true match is inside B (13 + 23 < 40, 9 + 19 < 31) and inside the window.
    assert_eq!(result.matches.len(), points.len());
    assert!(result.matches.iter().all(exact));
    // The whole-image search needs no radius, for every thread count and either similarity.
    for threads in [1, 2, 5] {
        for similarity in [Similarity::Dot, Similarity::Cosine] {
            let whole = MatchOptions {
                radius: 0,
                whole_image: true,
                threads,
                similarity,
                ..window.clone()
            };
            let result = match_points(&a, &b, &points, &whole, &|_| {}).unwrap();
            assert_eq!(result.stages[1].stage, "best match in B");
            assert_eq!(result.matches.len(), points.len(), "{:?}", result.stages);
            assert!(result.matches.iter().all(exact));
            // ±60 in 32 channels: dot 32·3600; normalised ±22 (127/√32 = 22.45): 32·484.
            let expected = match similarity {
                Similarity::Dot => 32.0 * 3600.0,
                Similarity::Cosine => 32.0 * 484.0,
            };
            assert!(result.matches.iter().all(|m| m.score == expected));
        }
    }
    // Backward: the other way round, B's points into A.
    let back_points = vec![(13, 9), (39, 30)];
    let whole = MatchOptions {
        whole_image: true,
        subpixel: false,
        fb_threshold: None,
        mutual: true,
        ..MatchOptions::default()
    };
    let result = match_points(&b, &a, &back_points, &whole, &|_| {}).unwrap();
    // (39, 30) is scene point (26, 21), outside A: whatever it finds is not mutual.
    assert_eq!(result.matches.len(), 1);
    assert_eq!((result.matches[0].x2, result.matches[0].y2), (0.0, 0.0));
}

/// Cosine similarity stops a high-norm pixel of B from winning everywhere.
#[test]
fn cosine_ignores_descriptor_norms() {
    let a = DescriptorMap::new(2, 1, 2, vec![10i8, 1, 1, 10]).unwrap();
    // B: (x = 0) a long vector between both directions, (1) A's first, (2) A's second.
    let b = DescriptorMap::new(3, 1, 2, vec![100i8, 100, 10, 1, 1, 10]).unwrap();
    let run = |similarity| {
        let options = MatchOptions {
            whole_image: true,
            similarity,
            fb_threshold: None,
            subpixel: false,
            ..MatchOptions::default()
        };
        let result = match_points(&a, &b, &[(0, 0), (1, 0)], &options, &|_| {}).unwrap();
        result.matches.iter().map(|m| m.x2).collect::<Vec<_>>()
    };
    assert_eq!(run(Similarity::Dot), vec![0.0, 0.0]);
    assert_eq!(run(Similarity::Cosine), vec![1.0, 2.0]);
}

#[test]
fn mismatched_channels_and_outside_points_are_errors() {
    let a = DescriptorMap::new(2, 2, 1, vec![1i8; 4]).unwrap();
    let b = DescriptorMap::new(2, 2, 2, vec![1i8; 8]).unwrap();
    let options = MatchOptions::default();
    assert!(matches!(
        match_points(&a, &b, &[(0, 0)], &options, &|_| {}),
        Err(MatchError::ChannelMismatch { a: 1, b: 2 })
    ));
    assert!(matches!(
        match_points(&a, &a, &[(2, 0)], &options, &|_| {}),
        Err(MatchError::PointOutside { x: 2, y: 0, .. })
    ));
}

#[test]
fn subpixel_refinement_finds_the_parabola_vertex() {
    let a = DescriptorMap::new(1, 1, 1, vec![1.0f32]).unwrap();
    let row: Vec<f32> = (0..5).map(|x| 10.0 - (x as f32 - 2.25).powi(2)).collect();
    let b = DescriptorMap::new(5, 1, 1, row).unwrap();
    let options = MatchOptions {
        radius: 4,
        fb_threshold: None,
        ..MatchOptions::default()
    };
    let result = match_points(&a, &b, &[(0, 0)], &options, &|_| {}).unwrap();
    assert_eq!(result.matches.len(), 1);
    assert_eq!((result.matches[0].x2, result.matches[0].y2), (2.25, 0.0));
    assert_eq!(result.matches[0].score, f64::from(10.0f32 - 0.0625));
}

#[test]
fn a_row_only_search_refines_along_x_only() {
    // B: a parabola in x peaking at 2.25 on row 1, and rows 0 and 2 that pull a vertical
    // parabola up to y = 1 − 0.5·2.5/3.5 when one is fitted.
    let a = DescriptorMap::new(1, 3, 1, vec![0.0f32, 1.0, 0.0]).unwrap();
    let mut rows = Vec::new();
    for y in 0..3 {
        for x in 0..5 {
            let peak = 10.0 - (x as f32 - 2.25).powi(2);
            rows.push(if y == 0 {
                peak - 0.5
            } else if y == 1 {
                peak
            } else {
                peak - 3.0
            });
        }
    }
    let b = DescriptorMap::new(5, 3, 1, rows).unwrap();
    for (radius_y, y2) in [(Some(0), 1.0), (None, 1.0 - 1.25 / 3.5)] {
        let options = MatchOptions {
            radius: 4,
            radius_y,
            fb_threshold: None,
            ..MatchOptions::default()
        };
        let result = match_points(&a, &b, &[(0, 1)], &options, &|_| {}).unwrap();
        assert_eq!(result.matches[0].x2, 2.25);
        assert!((result.matches[0].y2 - y2).abs() < 1e-6, "{radius_y:?}");
    }
}

#[test]
fn score_and_ratio_filters_count_exactly() {
    let a = DescriptorMap::new(2, 1, 1, vec![1i8, 1]).unwrap();
    let b = DescriptorMap::new(5, 1, 1, vec![0i8, 10, 0, 0, 9]).unwrap();
    for whole_image in [false, true] {
        let run = |min_score, ratio| {
            let options = MatchOptions {
                radius: 4,
                whole_image,
                fb_threshold: None,
                min_score,
                ratio,
                subpixel: false,
                ..MatchOptions::default()
            };
            match_points(&a, &b, &[(0, 0), (1, 0)], &options, &|_| {}).unwrap()
        };
        // Both points see all of B: best 10 at x = 1, best outside its 3×3 is 9 at x = 4.
        assert_eq!(run(None, Some(0.9)).matches.len(), 2);
        let dropped = run(Some(10.0), Some(0.8));
        let counts: Vec<usize> = dropped.stages.iter().map(|s| s.remaining).collect();
        assert_eq!(counts, vec![2, 2, 2, 0]);
        assert_eq!(dropped.stages[2].stage, "score >= 10");
        assert_eq!(run(Some(11.0), None).matches.len(), 0);
    }
}

#[test]
fn forward_backward_threshold_is_inclusive() {
    // A pixel 0 matches B pixel 2; B pixel 2's best match in A is pixel 3 (‖3 − 0‖ = 3).
    let a = DescriptorMap::new(4, 1, 1, vec![1.0f32, 0.0, 0.0, 2.0]).unwrap();
    let b = DescriptorMap::new(4, 1, 1, vec![0.0f32, 0.0, 5.0, 0.0]).unwrap();
    let run = |t: f32| {
        let options = MatchOptions {
            radius: 3,
            fb_threshold: Some(t),
            subpixel: false,
            ..MatchOptions::default()
        };
        match_points(&a, &b, &[(0, 0)], &options, &|_| {}).unwrap()
    };
    assert_eq!(run(3.0).matches.len(), 1);
    assert_eq!(run(2.9).matches.len(), 0);
    assert_eq!(
        run(2.9).stages.last().unwrap().stage,
        "forward-backward <= 2.9 px"
    );
}

/// Geometric verification keeps the matches of the dominant shift and writes the model.
#[test]
fn homography_verification_keeps_the_consistent_matches() {
    let a = coded_map(32, 24, (0, 0));
    let b = coded_map(32, 24, (4, 3));
    let points = grid_points(32, 24, 2).unwrap();
    let options = MatchOptions {
        whole_image: true,
        subpixel: false,
        fb_threshold: None,
        geometry: Some(GeometryOptions::new(GeometryKind::Homography)),
        ..MatchOptions::default()
    };
    let result = match_points(&a, &b, &points, &options, &|_| {}).unwrap();
    let record = result.geometry.unwrap();
    assert_eq!(record.kind, GeometryKind::Homography);
    // Sources with x ≤ 27 and y ≤ 20 have their match in B: 14 · 11 grid points, all kept.
    // The others found wrong matches; one may land within 3 px of where H sends its source.
    let exact = |m: &Match| (m.x2 - m.x, m.y2 - m.y) == (4.0, 3.0);
    assert_eq!(result.matches.iter().filter(|m| exact(m)).count(), 14 * 11);
    assert_eq!(record.inliers, result.matches.len());
    assert!(record.inliers <= 14 * 11 + 3, "{}", record.inliers);
    let h = record.matrix;
    for p in [[0.0, 0.0], [31.0, 0.0], [0.0, 23.0], [31.0, 23.0]] {
        let q = geometry::transfer(&h, p).unwrap();
        assert!((q[0] - p[0] - 4.0).hypot(q[1] - p[1] - 3.0) < 0.5, "{h:?}");
    }
    assert_eq!(result.stages.last().unwrap().stage, "homography <= 3 px");
    let too_few = match_points(&a, &b, &points[..3], &options, &|_| {}).unwrap_err();
    assert!(
        too_few.to_string().contains("at least 4 matches"),
        "{too_few}"
    );
}
