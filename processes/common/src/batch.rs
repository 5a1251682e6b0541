//! One iteration's training samples as a consumer (dynamics-fitter, ilqr, ewc-learner) collects
//! them: ordered by sample index whatever the arrival order, duplicates ignored.

use smtgps_shared::shape::Shape;
use smtgps_wire::TrajectorySlices;

use crate::StageId;

/// Samples `0..n` of one (task, iteration), states and actions laid out sample-major exactly as
/// the single-process loop lays them out for the dynamics fit.
#[derive(Debug, Clone, PartialEq)]
pub struct IterationBatch {
    /// (task, iteration).
    pub id: StageId,
    shape: Shape,
    n: usize,
    /// (n, T, dX).
    pub xs: Vec<f64>,
    /// (n, T, dU).
    pub us: Vec<f64>,
    /// (n, T).
    pub costs: Vec<f64>,
    have: Vec<bool>,
}

/// What [`IterationBatch::offer`] did with a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offer {
    /// Stored.
    Stored,
    /// Already had it (a duplicate, ignored).
    Duplicate,
    /// Not of this batch (another id, or an index ≥ n).
    Outside,
}

impl IterationBatch {
    /// An empty batch of `n` samples of `shape` for `id`.
    pub fn new(id: StageId, shape: Shape, n: usize) -> Self {
        IterationBatch {
            id,
            shape,
            n,
            xs: vec![0.0; n * shape.t * shape.dx],
            us: vec![0.0; n * shape.t * shape.du],
            costs: vec![0.0; n * shape.t],
            have: vec![false; n],
        }
    }

    /// Stores sample `sample` of `id` (copied out of the received message).
    pub fn offer(&mut self, id: StageId, sample: u32, tr: &TrajectorySlices<'_>) -> Offer {
        let i = sample as usize;
        if id != self.id || i >= self.n || tr.shape != self.shape {
            return Offer::Outside;
        }
        if self.have[i] {
            return Offer::Duplicate;
        }
        let (t, dx, du) = (self.shape.t, self.shape.dx, self.shape.du);
        self.xs[i * t * dx..(i + 1) * t * dx].copy_from_slice(tr.xs);
        self.us[i * t * du..(i + 1) * t * du].copy_from_slice(tr.us);
        self.costs[i * t..(i + 1) * t].copy_from_slice(tr.costs);
        self.have[i] = true;
        Offer::Stored
    }

    /// Whether every sample is in.
    pub fn is_complete(&self) -> bool {
        self.have.iter().all(|h| *h)
    }

    /// How many samples are in.
    pub fn count(&self) -> usize {
        self.have.iter().filter(|h| **h).count()
    }

    /// Samples per batch.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True for a batch of no samples.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The shape of each sample.
    pub fn shape(&self) -> Shape {
        self.shape
    }

    /// (xs, us) of sample i.
    pub fn sample(&self, i: usize) -> (&[f64], &[f64]) {
        let (t, dx, du) = (self.shape.t, self.shape.dx, self.shape.du);
        (
            &self.xs[i * t * dx..(i + 1) * t * dx],
            &self.us[i * t * du..(i + 1) * t * du],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj(shape: Shape, v: f64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        (
            vec![v; shape.t * shape.dx],
            vec![-v; shape.t * shape.du],
            vec![v * 2.0; shape.t],
        )
    }

    #[test]
    fn orders_by_sample_and_ignores_duplicates_and_strangers() {
        let shape = Shape::new(3, 2, 1);
        let mut b = IterationBatch::new((1, 2), shape, 3);
        for (i, v) in [(2u32, 3.0), (0, 1.0), (2, 9.0), (1, 2.0)] {
            let (xs, us, costs) = traj(shape, v);
            let tr = TrajectorySlices {
                shape,
                xs: &xs,
                us: &us,
                costs: &costs,
            };
            let r = b.offer((1, 2), i, &tr);
            assert_eq!(r == Offer::Duplicate, v == 9.0);
            assert_eq!(b.offer((1, 3), i, &tr), Offer::Outside);
            assert_eq!(b.offer((1, 2), 3, &tr), Offer::Outside);
        }
        assert!(b.is_complete());
        assert_eq!(b.sample(0).0, &[1.0; 6]);
        assert_eq!(b.sample(2).0, &[3.0; 6]);
        assert_eq!(b.sample(1).1, &[-2.0; 3]);
    }
}
