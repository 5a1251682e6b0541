//! Array shapes shared by trajectories, dynamics and controllers.
//!
//! Every multi-dimensional array in the core is a flat row-major `Vec<f64>` in numpy index order
//! (for example dynamics `fm` is (T, dX, dX + dU)), state first, then action. That is the layout
//! of the reference cases and of the shared-memory payloads.

/// Horizon T, state dimension dX and action dimension dU of one problem.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Shape {
    /// Horizon T (time steps).
    pub t: usize,
    /// State dimension dX.
    pub dx: usize,
    /// Action dimension dU.
    pub du: usize,
}

impl Shape {
    /// Creates a shape.
    pub fn new(t: usize, dx: usize, du: usize) -> Self {
        Self { t, dx, du }
    }

    /// dX + dU, the size of a state-action vector [x; u].
    pub fn n(&self) -> usize {
        self.dx + self.du
    }

    /// 2 dX + dU, the size of a transition vector [x; u; x'].
    pub fn d(&self) -> usize {
        2 * self.dx + self.du
    }
}
