//! The interpolation itself (see the module docs of [`crate::flow`]).

use serde::Serialize;

use crate::evaluate::nearest_valid;
use crate::flow_io::Flow;

use super::edges::edge_map;
use super::geodesic::{geodesic_voronoi, nearest_seeds, seed_graph, Voronoi};
use super::{FlowError, InterpolationOptions, Method, Seed};

/// An affine fit falls back to the weighted mean when the weighted covariance of its seeds'
/// positions has an eigenvalue below this (px²): the seeds lie (nearly) on a line or a point.
const MIN_SPREAD: f64 = 1.0;
/// … or when an entry of the fitted Jacobian `∂u/∂p` exceeds this in magnitude (a flow that
/// changes by more than this many pixels per pixel is an extrapolation artefact, not motion).
const MAX_JACOBIAN: f64 = 0.25;

/// What [`interpolate`] did.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct InterpolationReport {
    /// Seeds given.
    pub seeds: usize,
    /// Seeds dropped by the outlier filter.
    pub outliers: usize,
    /// Cells interpolated by an affine fit.
    pub affine_cells: usize,
    /// Cells interpolated by the weighted mean (NW, or LA's fallback).
    pub mean_cells: usize,
}

/// The per-cell model: `u(p) = u₀ + J·(p − s)`.
#[derive(Clone, Copy, Debug)]
struct CellModel {
    origin: [f64; 2],
    u0: [f64; 2],
    jacobian: [[f64; 2]; 2],
}

impl CellModel {
    fn at(&self, x: usize, y: usize) -> [f32; 2] {
        let (dx, dy) = (x as f64 - self.origin[0], y as f64 - self.origin[1]);
        let j = &self.jacobian;
        [
            (self.u0[0] + j[0][0] * dx + j[0][1] * dy) as f32,
            (self.u0[1] + j[1][0] * dx + j[1][1] * dy) as f32,
        ]
    }
}

/// The grid cost `1 + λ·e(p)`.
fn grid_cost(
    luma: &[f32],
    width: usize,
    height: usize,
    options: &InterpolationOptions,
) -> Vec<f32> {
    edge_map(luma, width, height, options.edge_sigma)
        .iter()
        .map(|e| 1.0 + options.edge_weight * e)
        .collect()
}

fn median(values: &mut [f32]) -> f32 {
    values.sort_by(f32::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

/// Weighted mean of the neighbours' flows (NW).
fn weighted_mean(seeds: &[Seed], neighbours: &[(u32, f32)], tau: f32) -> [f64; 2] {
    let (mut sum, mut total) = ([0.0f64; 2], 0.0f64);
    for &(s, d) in neighbours {
        let w = f64::from(-d / tau).exp().max(1e-300);
        sum[0] += w * f64::from(seeds[s as usize].flow[0]);
        sum[1] += w * f64::from(seeds[s as usize].flow[1]);
        total += w;
    }
    [sum[0] / total, sum[1] / total]
}

/// Weighted least-squares affine fit around seed `origin`, or `None` if degenerate.
fn affine_fit(
    seeds: &[Seed],
    origin: &Seed,
    neighbours: &[(u32, f32)],
    tau: f32,
    ridge: f64,
) -> Option<CellModel> {
    if neighbours.len() < 3 {
        return None;
    }
    let (ox, oy) = (origin.x as f64, origin.y as f64);
    // Weighted moments of φ = (dx, dy, 1).
    let mut m = [[0.0f64; 3]; 3];
    let mut b = [[0.0f64; 3]; 2];
    for &(s, d) in neighbours {
        let seed = &seeds[s as usize];
        let w = f64::from(-d / tau).exp().max(1e-300);
        let phi = [seed.x as f64 - ox, seed.y as f64 - oy, 1.0];
        for r in 0..3 {
            for c in 0..3 {
                m[r][c] += w * phi[r] * phi[c];
            }
            b[0][r] += w * phi[r] * f64::from(seed.flow[0]);
            b[1][r] += w * phi[r] * f64::from(seed.flow[1]);
        }
    }
    let total = m[2][2];
    let (mx, my) = (m[0][2] / total, m[1][2] / total);
    let cxx = m[0][0] / total - mx * mx;
    let cyy = m[1][1] / total - my * my;
    let cxy = m[0][1] / total - mx * my;
    let half_trace = 0.5 * (cxx + cyy);
    let smallest = half_trace - (0.25 * (cxx - cyy).powi(2) + cxy * cxy).sqrt();
    if smallest.is_nan() || smallest < MIN_SPREAD {
        return None;
    }
    // Ridge on the Jacobian: minimise Σ w‖u − u₀ − J·d‖² + ρ·Σw·‖J‖², so a cell whose seeds
    // spread little (≲ √ρ px) leans towards a constant flow rather than fitting their noise.
    m[0][0] += ridge * total;
    m[1][1] += ridge * total;
    let det = |a: &[[f64; 3]; 3]| {
        a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
    };
    let d = det(&m);
    if d.is_nan() || d.abs() <= 1e-12 * total.powi(3) {
        return None;
    }
    // Cramer's rule per flow component: coefficients (J_x, J_y, u₀).
    let mut coefficients = [[0.0f64; 3]; 2];
    for (component, rhs) in b.iter().enumerate() {
        for unknown in 0..3 {
            let mut replaced = m;
            for (row, value) in replaced.iter_mut().zip(rhs) {
                row[unknown] = *value;
            }
            coefficients[component][unknown] = det(&replaced) / d;
        }
    }
    let jacobian = [
        [coefficients[0][0], coefficients[0][1]],
        [coefficients[1][0], coefficients[1][1]],
    ];
    if jacobian
        .iter()
        .flatten()
        .any(|j| j.is_nan() || j.abs() > MAX_JACOBIAN)
    {
        return None;
    }
    Some(CellModel {
        origin: [ox, oy],
        u0: [coefficients[0][2], coefficients[1][2]],
        jacobian,
    })
}

/// Voronoi cells and each seed's `k` nearest seeds (itself first).
fn neighbourhoods(
    cost: &[f32],
    width: usize,
    height: usize,
    seeds: &[Seed],
    k: usize,
) -> (Voronoi, Vec<Vec<(u32, f32)>>) {
    let pixels: Vec<usize> = seeds.iter().map(|s| s.y * width + s.x).collect();
    let voronoi = geodesic_voronoi(cost, width, height, &pixels);
    let graph = seed_graph(&voronoi, cost, width, height, seeds.len());
    let near = (0..seeds.len() as u32)
        .map(|s| nearest_seeds(&graph, s, k))
        .collect();
    (voronoi, near)
}

/// Dense flow over the `width × height` image whose luma (row-major, `[0, 1]`) is `luma`, from
/// `seeds` (distinct pixels inside the image, e.g. from
/// [`seeds_from_matches`](super::seeds_from_matches)). Every pixel of the result is valid.
///
/// # Errors
/// No seeds, a luma buffer of the wrong size, options out of range
/// ([`InterpolationOptions::validate`]), or a seed outside the image.
pub fn interpolate(
    luma: &[f32],
    width: usize,
    height: usize,
    seeds: &[Seed],
    options: &InterpolationOptions,
) -> Result<(Flow, InterpolationReport), FlowError> {
    options.validate()?;
    if width == 0 || height == 0 || luma.len() != width * height {
        return Err(FlowError::ImageSize {
            width,
            height,
            pixels: luma.len(),
        });
    }
    if seeds.is_empty() {
        return Err(FlowError::NoSeeds);
    }
    if let Some(s) = seeds.iter().find(|s| s.x >= width || s.y >= height) {
        return Err(FlowError::SeedOutside {
            x: s.x as f32,
            y: s.y as f32,
            width,
            height,
        });
    }
    let mut report = InterpolationReport {
        seeds: seeds.len(),
        outliers: 0,
        affine_cells: 0,
        mean_cells: 0,
    };
    if options.method == Method::Nearest {
        let mut index = vec![u32::MAX; width * height];
        for (i, s) in seeds.iter().enumerate() {
            index[s.y * width + s.x] = i as u32;
        }
        let valid: Vec<bool> = index.iter().map(|&i| i != u32::MAX).collect();
        let nearest = nearest_valid(width, height, &valid).ok_or(FlowError::NoSeeds)?;
        let vectors = nearest
            .iter()
            .map(|&p| Some(seeds[index[p] as usize].flow))
            .collect();
        let flow = Flow::from_vectors(width, height, vectors).map_err(|_| FlowError::NoSeeds)?;
        return Ok((flow, report));
    }
    let cost = grid_cost(luma, width, height, options);
    let (mut voronoi, mut near) = neighbourhoods(&cost, width, height, seeds, options.k);
    let mut kept: Vec<Seed> = seeds.to_vec();
    if let Some(threshold) = options.outlier_threshold {
        let keep: Vec<bool> = (0..seeds.len())
            .map(|s| {
                let others: Vec<&(u32, f32)> = near[s].iter().skip(1).collect();
                if others.len() < 3 {
                    return true;
                }
                let mut us: Vec<f32> = others
                    .iter()
                    .map(|(t, _)| seeds[*t as usize].flow[0])
                    .collect();
                let mut vs: Vec<f32> = others
                    .iter()
                    .map(|(t, _)| seeds[*t as usize].flow[1])
                    .collect();
                let (mu, mv) = (median(&mut us), median(&mut vs));
                (seeds[s].flow[0] - mu).hypot(seeds[s].flow[1] - mv) <= threshold
            })
            .collect();
        let survivors: Vec<Seed> = seeds
            .iter()
            .zip(&keep)
            .filter(|(_, &k)| k)
            .map(|(s, _)| *s)
            .collect();
        // Keep every seed rather than none.
        if !survivors.is_empty() && survivors.len() < seeds.len() {
            report.outliers = seeds.len() - survivors.len();
            kept = survivors;
            (voronoi, near) = neighbourhoods(&cost, width, height, &kept, options.k);
        }
    }
    let models: Vec<CellModel> = kept
        .iter()
        .zip(&near)
        .map(|(seed, neighbours)| {
            let fit = match options.method {
                Method::Affine => affine_fit(
                    &kept,
                    seed,
                    neighbours,
                    options.tau,
                    f64::from(options.ridge),
                ),
                _ => None,
            };
            match fit {
                Some(model) => {
                    report.affine_cells += 1;
                    model
                }
                None => {
                    report.mean_cells += 1;
                    CellModel {
                        origin: [seed.x as f64, seed.y as f64],
                        u0: weighted_mean(&kept, neighbours, options.tau),
                        jacobian: [[0.0; 2]; 2],
                    }
                }
            }
        })
        .collect();
    let vectors = (0..width * height)
        .map(|p| Some(models[voronoi.label[p] as usize].at(p % width, p / width)))
        .collect();
    let flow = Flow::from_vectors(width, height, vectors).map_err(|_| FlowError::BadOption {
        name: "tau",
        value: f64::from(options.tau),
        expected: "a value that keeps the fits finite",
    })?;
    Ok((flow, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_seeds(
        width: usize,
        height: usize,
        step: usize,
        f: impl Fn(f32, f32) -> [f32; 2],
    ) -> Vec<Seed> {
        let mut seeds = Vec::new();
        for y in (1..height).step_by(step) {
            for x in (1..width).step_by(step) {
                seeds.push(Seed {
                    x,
                    y,
                    flow: f(x as f32, y as f32),
                });
            }
        }
        seeds
    }

    #[test]
    fn an_affine_field_is_reproduced_by_la_and_approximated_by_nn() {
        let (w, h) = (40, 30);
        let luma: Vec<f32> = (0..w * h).map(|i| ((i * 37) % 11) as f32 / 11.0).collect();
        let field = |x: f32, y: f32| [2.0 + 0.05 * x - 0.02 * y, -1.0 + 0.03 * y];
        let seeds = grid_seeds(w, h, 5, field);
        // Without a ridge (the default), LA reproduces an affine field.
        let (flow, report) =
            interpolate(&luma, w, h, &seeds, &InterpolationOptions::default()).unwrap();
        assert_eq!(report.outliers, 0);
        assert!(report.affine_cells > 0);
        let nn = InterpolationOptions {
            method: Method::Nearest,
            ..Default::default()
        };
        let (nearest, _) = interpolate(&luma, w, h, &seeds, &nn).unwrap();
        let ridge = InterpolationOptions {
            ridge: 1000.0,
            ..Default::default()
        };
        let (ridged, _) = interpolate(&luma, w, h, &seeds, &ridge).unwrap();
        let (mut la_error, mut nn_error, mut ridged_error) = (0.0f32, 0.0f32, 0.0f32);
        for y in 0..h {
            for x in 0..w {
                let truth = field(x as f32, y as f32);
                let e = |f: [f32; 2]| (f[0] - truth[0]).hypot(f[1] - truth[1]);
                la_error = la_error.max(e(flow.get(x, y).unwrap()));
                nn_error = nn_error.max(e(nearest.get(x, y).unwrap()));
                ridged_error = ridged_error.max(e(ridged.get(x, y).unwrap()));
            }
        }
        // A strong ridge flattens the fit towards the weighted mean: no longer exact.
        assert!(ridged_error > 0.05, "ridge {ridged_error}");
        assert!(la_error < 1e-3, "LA max error {la_error}");
        assert!(nn_error > 0.1, "NN max error {nn_error}");
    }

    #[test]
    fn an_outlier_seed_is_dropped_and_errors_are_typed() {
        let (w, h) = (30, 30);
        let luma = vec![0.5; w * h];
        let mut seeds = grid_seeds(w, h, 4, |_, _| [3.0, 1.0]);
        seeds[10].flow = [40.0, -20.0];
        let (flow, report) =
            interpolate(&luma, w, h, &seeds, &InterpolationOptions::default()).unwrap();
        assert_eq!(report.outliers, 1);
        assert!(flow
            .vectors()
            .iter()
            .flatten()
            .all(|f| (f[0] - 3.0).abs() < 1e-4 && (f[1] - 1.0).abs() < 1e-4));
        let options = InterpolationOptions::default();
        assert_eq!(
            interpolate(&luma, w, h, &[], &options).unwrap_err(),
            FlowError::NoSeeds
        );
        assert!(matches!(
            interpolate(&luma, w, h + 1, &seeds, &options),
            Err(FlowError::ImageSize { .. })
        ));
        let bad = InterpolationOptions {
            tau: 0.0,
            ..Default::default()
        };
        assert!(matches!(
            interpolate(&luma, w, h, &seeds, &bad),
            Err(FlowError::BadOption { name: "tau", .. })
        ));
        let outside = [Seed {
            x: 30,
            y: 0,
            flow: [0.0; 2],
        }];
        assert!(matches!(
            interpolate(&luma, w, h, &outside, &options),
            Err(FlowError::SeedOutside { .. })
        ));
    }
}
