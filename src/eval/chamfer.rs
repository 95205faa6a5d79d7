//! Bidirectional Chamfer distance between two point sets, through a small static k-d tree.

use nalgebra::Point3;
use rayon::prelude::*;
use serde::Serialize;

/// A static 3-D k-d tree over borrowed points: exact nearest-neighbour queries.
///
/// Built once by median splits on the axis of largest spread (`select_nth_unstable`, O(n log n));
/// each query descends to the query's leaf and backtracks only into subtrees whose splitting
/// plane is closer than the best distance found.
#[derive(Debug)]
pub struct KdTree<'a> {
    points: &'a [Point3<f64>],
    /// Point indices, arranged so the node of range `lo..hi` is at `(lo + hi) / 2`.
    order: Vec<usize>,
    /// Split axis of the node at each position of `order`.
    axis: Vec<u8>,
}

impl<'a> KdTree<'a> {
    /// Builds the tree over `points`.
    pub fn new(points: &'a [Point3<f64>]) -> Self {
        let mut tree = KdTree {
            points,
            order: (0..points.len()).collect(),
            axis: vec![0; points.len()],
        };
        tree.build(0, points.len());
        tree
    }

    fn build(&mut self, lo: usize, hi: usize) {
        if hi - lo <= 1 {
            return;
        }
        let pts = self.points;
        let mut min = [f64::INFINITY; 3];
        let mut max = [f64::NEG_INFINITY; 3];
        for &k in &self.order[lo..hi] {
            for a in 0..3 {
                min[a] = min[a].min(pts[k][a]);
                max[a] = max[a].max(pts[k][a]);
            }
        }
        let axis = (0..3)
            .max_by(|&a, &b| (max[a] - min[a]).total_cmp(&(max[b] - min[b])))
            .unwrap_or(0);
        let mid = (lo + hi) / 2;
        self.order[lo..hi]
            .select_nth_unstable_by(mid - lo, |&a, &b| pts[a][axis].total_cmp(&pts[b][axis]));
        self.axis[mid] = axis as u8;
        self.build(lo, mid);
        self.build(mid + 1, hi);
    }

    /// Index and squared distance of the point nearest `q`; `None` for an empty tree.
    pub fn nearest(&self, q: &Point3<f64>) -> Option<(usize, f64)> {
        let mut best = (usize::MAX, f64::INFINITY);
        self.search(q, 0, self.order.len(), &mut best);
        (best.0 != usize::MAX).then_some(best)
    }

    fn search(&self, q: &Point3<f64>, lo: usize, hi: usize, best: &mut (usize, f64)) {
        if lo >= hi {
            return;
        }
        let mid = (lo + hi) / 2;
        let k = self.order[mid];
        let p = &self.points[k];
        let d2 = (p - q).norm_squared();
        if d2 < best.1 {
            *best = (k, d2);
        }
        let a = self.axis[mid] as usize;
        let diff = q[a] - p[a];
        let (near, far) = if diff < 0.0 {
            ((lo, mid), (mid + 1, hi))
        } else {
            ((mid + 1, hi), (lo, mid))
        };
        self.search(q, near.0, near.1, best);
        if diff * diff < best.1 {
            self.search(q, far.0, far.1, best);
        }
    }
}

/// The deviation between a planned patch `P` and an executed patch `E`, mm.
///
/// With `d(x, S) = min_{y∈S} |x − y|` over the samples:
/// `planned_to_executed_mean_mm = (1/|P|) Σ_{p∈P} d(p, E)`,
/// `executed_to_planned_mean_mm = (1/|E|) Σ_{e∈E} d(e, P)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Chamfer {
    /// Mean over the planned samples of the distance to the executed set.
    pub planned_to_executed_mean_mm: f64,
    /// Mean over the executed samples of the distance to the planned set.
    pub executed_to_planned_mean_mm: f64,
    /// The deviation the scores use: the mean of the two directed means.
    pub mean_mm: f64,
    /// The sum variant: the two directed means added.
    pub sum_mm: f64,
    /// The largest nearest-neighbour distance in either direction (Hausdorff distance of the
    /// samples).
    pub max_mm: f64,
}

/// The bidirectional Chamfer distance between `planned` and `executed`; `None` when either
/// set is empty (an unexecuted plane has no distance).
pub fn chamfer(planned: &[Point3<f64>], executed: &[Point3<f64>]) -> Option<Chamfer> {
    if planned.is_empty() || executed.is_empty() {
        return None;
    }
    let directed = |from: &[Point3<f64>], to: &[Point3<f64>]| {
        let tree = KdTree::new(to);
        let (sum, max) = from
            .par_iter()
            .map(|q| {
                let d = tree.nearest(q).map_or(f64::INFINITY, |(_, d2)| d2.sqrt());
                (d, d)
            })
            .reduce(|| (0.0, 0.0), |a, b| (a.0 + b.0, a.1.max(b.1)));
        (sum / from.len() as f64, max)
    };
    let (pe, pe_max) = directed(planned, executed);
    let (ep, ep_max) = directed(executed, planned);
    Some(Chamfer {
        planned_to_executed_mean_mm: pe,
        executed_to_planned_mean_mm: ep,
        mean_mm: (pe + ep) / 2.0,
        sum_mm: pe + ep,
        max_mm: pe_max.max(ep_max),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn kd_tree_matches_brute_force() {
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        let mut r = |a: f64| rng.random_range(-a..a);
        // A thin slab (the shape of a cut patch) and queries around it.
        let pts: Vec<Point3<f64>> = (0..2000)
            .map(|_| Point3::new(r(30.0), r(10.0), r(0.2)))
            .collect();
        let tree = KdTree::new(&pts);
        for _ in 0..500 {
            let q = Point3::new(r(40.0), r(20.0), r(5.0));
            let brute = pts
                .iter()
                .map(|p| (p - q).norm_squared())
                .fold(f64::INFINITY, f64::min);
            let (k, d2) = tree.nearest(&q).unwrap();
            assert_eq!(d2, brute);
            assert_eq!((pts[k] - q).norm_squared(), d2);
        }
        assert!(KdTree::new(&[]).nearest(&Point3::origin()).is_none());
    }

    #[test]
    fn variants_on_two_small_sets() {
        // P = {0, 2} on x, E = {3}: P→E distances 3 and 1 (mean 2), E→P 1 (mean 1).
        let p = [Point3::new(0.0, 0.0, 0.0), Point3::new(2.0, 0.0, 0.0)];
        let e = [Point3::new(3.0, 0.0, 0.0)];
        let c = chamfer(&p, &e).unwrap();
        assert_eq!(c.planned_to_executed_mean_mm, 2.0);
        assert_eq!(c.executed_to_planned_mean_mm, 1.0);
        assert_eq!((c.mean_mm, c.sum_mm, c.max_mm), (1.5, 3.0, 3.0));
        assert!(chamfer(&p, &[]).is_none());
    }
}
