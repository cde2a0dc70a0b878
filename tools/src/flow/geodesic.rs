//! Geodesic distances on the edge-weighted pixel grid, and the seed graph built from them.
//!
//! - [`geodesic_voronoi`]: exact multi-source Dijkstra on the 8-connected grid; the cost of the
//!   step between neighbours `p`, `q` is `(c(p) + c(q))/2 · ‖p − q‖` (1 or √2). Every pixel
//!   gets the distance to its geodesically nearest seed and that seed's index (ties: the seed
//!   popped first, i.e. smaller distance, then smaller pixel index — deterministic).
//! - [`seed_graph`]: EpicFlow's approximation of seed-to-seed geodesic distances. Two seeds are
//!   adjacent when their cells touch; the edge weight is the shortest path through the shared
//!   boundary, `min d(p) + step(p, q) + d(q)` over touching pixels `p`, `q` of the two cells.
//! - [`nearest_seeds`]: the `k` nearest seeds of a seed by Dijkstra on that graph.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};

/// The geodesic Voronoi partition of the grid by the seeds.
#[derive(Clone, Debug)]
pub struct Voronoi {
    /// For every pixel, the index of its nearest seed.
    pub label: Vec<u32>,
    /// For every pixel, the geodesic distance to that seed.
    pub distance: Vec<f32>,
}

const NEIGHBOURS: [(isize, isize, f32); 8] = [
    (-1, 0, 1.0),
    (1, 0, 1.0),
    (0, -1, 1.0),
    (0, 1, 1.0),
    (-1, -1, std::f32::consts::SQRT_2),
    (1, -1, std::f32::consts::SQRT_2),
    (-1, 1, std::f32::consts::SQRT_2),
    (1, 1, std::f32::consts::SQRT_2),
];

/// Multi-source Dijkstra from `seeds` (pixel indices `y·width + x`, distinct) over the grid
/// with per-pixel cost `cost` (positive). `seeds` must not be empty.
pub fn geodesic_voronoi(cost: &[f32], width: usize, height: usize, seeds: &[usize]) -> Voronoi {
    let n = width * height;
    let mut distance = vec![f32::INFINITY; n];
    let mut label = vec![u32::MAX; n];
    let mut done = vec![false; n];
    // Non-negative f32 order like their bit patterns, so the heap key is (bits, pixel).
    let mut heap = BinaryHeap::with_capacity(n / 4);
    for (s, &p) in seeds.iter().enumerate() {
        if distance[p] > 0.0 {
            distance[p] = 0.0;
            label[p] = s as u32;
            heap.push(Reverse((0u32, p as u32)));
        }
    }
    while let Some(Reverse((bits, p))) = heap.pop() {
        let p = p as usize;
        if done[p] || f32::from_bits(bits) > distance[p] {
            continue;
        }
        done[p] = true;
        let (x, y) = ((p % width) as isize, (p / width) as isize);
        for (dx, dy, length) in NEIGHBOURS {
            let (nx, ny) = (x + dx, y + dy);
            if nx < 0 || ny < 0 || nx >= width as isize || ny >= height as isize {
                continue;
            }
            let q = ny as usize * width + nx as usize;
            if done[q] {
                continue;
            }
            let candidate = distance[p] + 0.5 * (cost[p] + cost[q]) * length;
            if candidate < distance[q] {
                distance[q] = candidate;
                label[q] = label[p];
                heap.push(Reverse((candidate.to_bits(), q as u32)));
            }
        }
    }
    Voronoi { label, distance }
}

/// Adjacency lists of the seed graph (see the module docs), each sorted by neighbour index.
pub fn seed_graph(
    voronoi: &Voronoi,
    cost: &[f32],
    width: usize,
    height: usize,
    seeds: usize,
) -> Vec<Vec<(u32, f32)>> {
    let mut edges: HashMap<(u32, u32), f32> = HashMap::new();
    // Half of the neighbourhood: every unordered pixel pair once.
    let forward = [
        (1isize, 0isize, 1.0f32),
        (0, 1, 1.0),
        (1, 1, std::f32::consts::SQRT_2),
        (-1, 1, std::f32::consts::SQRT_2),
    ];
    for y in 0..height {
        for x in 0..width {
            let p = y * width + x;
            for (dx, dy, length) in forward {
                let (nx, ny) = (x as isize + dx, y as isize + dy);
                if nx < 0 || nx >= width as isize || ny >= height as isize {
                    continue;
                }
                let q = ny as usize * width + nx as usize;
                let (a, b) = (voronoi.label[p], voronoi.label[q]);
                if a == b {
                    continue;
                }
                let weight =
                    voronoi.distance[p] + voronoi.distance[q] + 0.5 * (cost[p] + cost[q]) * length;
                let key = (a.min(b), a.max(b));
                let entry = edges.entry(key).or_insert(f32::INFINITY);
                if weight < *entry {
                    *entry = weight;
                }
            }
        }
    }
    let mut graph = vec![Vec::new(); seeds];
    for (&(a, b), &w) in &edges {
        graph[a as usize].push((b, w));
        graph[b as usize].push((a, w));
    }
    for list in &mut graph {
        list.sort_by_key(|&(s, _)| s);
    }
    graph
}

/// The `k` seeds nearest to `source` on `graph` (itself first, at distance 0), as
/// `(seed, distance)` in order of distance (ties by seed index). Fewer when the graph's
/// component is smaller.
pub fn nearest_seeds(graph: &[Vec<(u32, f32)>], source: u32, k: usize) -> Vec<(u32, f32)> {
    let mut best: HashMap<u32, f32> = HashMap::new();
    let mut settled = Vec::with_capacity(k.min(graph.len()));
    let mut heap = BinaryHeap::new();
    best.insert(source, 0.0);
    heap.push(Reverse((0u32, source)));
    while let Some(Reverse((bits, s))) = heap.pop() {
        let d = f32::from_bits(bits);
        if best.get(&s).is_some_and(|&b| d > b) || settled.iter().any(|&(t, _)| t == s) {
            continue;
        }
        settled.push((s, d));
        if settled.len() == k {
            break;
        }
        for &(t, w) in &graph[s as usize] {
            let candidate = d + w;
            if best.get(&t).is_none_or(|&b| candidate < b) {
                best.insert(t, candidate);
                heap.push(Reverse((candidate.to_bits(), t)));
            }
        }
    }
    settled
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_are_euclidean_like_on_a_flat_grid_and_walls_cost() {
        let (w, h) = (9, 9);
        let cost = vec![1.0; w * h];
        let v = geodesic_voronoi(&cost, w, h, &[0, w * h - 1]);
        assert_eq!(v.distance[0], 0.0);
        assert!((v.distance[4] - 4.0).abs() < 1e-6);
        assert!((v.distance[3 * w + 3] - 3.0 * std::f32::consts::SQRT_2).abs() < 1e-5);
        assert_eq!(v.label[1], 0);
        assert_eq!(v.label[w * h - 2], 1);
        let graph = seed_graph(&v, &cost, w, h, 2);
        assert_eq!(graph[0].len(), 1);
        let near = nearest_seeds(&graph, 0, 5);
        assert_eq!(near.len(), 2);
        assert_eq!(near[0], (0, 0.0));
        assert!((near[1].1 - 8.0 * std::f32::consts::SQRT_2).abs() < 1.5);

        // A wall of cost 100 on column 4: the seed left of it owns the left side only.
        let mut walled = vec![1.0; w * h];
        for y in 0..h {
            walled[y * w + 4] = 100.0;
        }
        let v = geodesic_voronoi(&walled, w, h, &[4 * w + 1, 4 * w + 7, 4 * w + 8]);
        assert_eq!(v.label[4 * w + 3], 0);
        assert_eq!(v.label[4 * w + 5], 1);
        assert!(v.distance[4 * w + 5] < 3.0);
    }
}
