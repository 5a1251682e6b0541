//! The peg's test positions (docs/design.md §3): base offsets [x, y] of the arm, drawn once from
//! a fixed seed so that every method and every seed is measured at the same places.
//! - Table III: the square spanned by the four training conditions, split into its four
//!   quadrants, with `per_quadrant` offsets drawn uniformly in each (30: 120 in all).
//! - Fig. 4: `per_condition` offsets drawn uniformly in the square of half-width `radius` around
//!   each training condition (50: 200 in all).

use smtgps_shared::rng::Rng;

/// The seed of the test positions' draws (one stream for both experiments).
pub const POSITIONS_SEED: u64 = 20_190_520;

/// One test position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Position {
    /// The base offset [x, y] (m).
    pub offset: [f64; 2],
    /// The training condition it is drawn around (Fig. 4) or the quadrant it lies in
    /// (Table III), 0-based.
    pub group: usize,
}

/// The base offsets of the training conditions in task order.
pub fn training_offsets(config: &smtgps_shared::config::Config) -> Vec<[f64; 2]> {
    let conditions = config.conditions();
    config
        .run()
        .task_order
        .iter()
        .map(|&c| [conditions[c][0], conditions[c][1]])
        .collect()
}

/// The bounding box [x_lo, x_hi] × [y_lo, y_hi] of `conditions`.
fn bounds(conditions: &[[f64; 2]]) -> [[f64; 2]; 2] {
    let mut b = [[f64::INFINITY, f64::NEG_INFINITY]; 2];
    for c in conditions {
        for d in 0..2 {
            b[d][0] = b[d][0].min(c[d]);
            b[d][1] = b[d][1].max(c[d]);
        }
    }
    b
}

/// Table III's positions: `per_quadrant` in each quadrant of the conditions' square, quadrants
/// in the order (x low, y low), (x low, y high), (x high, y high), (x high, y low), which is
/// Table I's order of the conditions at their corners.
pub fn held_out(conditions: &[[f64; 2]], per_quadrant: usize) -> Vec<Position> {
    let [bx, by] = bounds(conditions);
    let (mx, my) = ((bx[0] + bx[1]) / 2.0, (by[0] + by[1]) / 2.0);
    let quadrants = [
        ([bx[0], mx], [by[0], my]),
        ([bx[0], mx], [my, by[1]]),
        ([mx, bx[1]], [my, by[1]]),
        ([mx, bx[1]], [by[0], my]),
    ];
    let mut rng = Rng::new(POSITIONS_SEED);
    let mut out = Vec::with_capacity(4 * per_quadrant);
    for (group, (x, y)) in quadrants.iter().enumerate() {
        for _ in 0..per_quadrant {
            out.push(Position {
                offset: [rng.uniform_in(x[0], x[1]), rng.uniform_in(y[0], y[1])],
                group,
            });
        }
    }
    out
}

/// Fig. 4's positions: `per_condition` around each condition, within ±`radius` in x and y.
pub fn around(conditions: &[[f64; 2]], per_condition: usize, radius: f64) -> Vec<Position> {
    let mut rng = Rng::new(POSITIONS_SEED ^ 0x4649_4734);
    let mut out = Vec::with_capacity(conditions.len() * per_condition);
    for (group, c) in conditions.iter().enumerate() {
        for _ in 0..per_condition {
            out.push(Position {
                offset: [
                    c[0] + rng.uniform_in(-radius, radius),
                    c[1] + rng.uniform_in(-radius, radius),
                ],
                group,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const TABLE_I: [[f64; 2]; 4] = [[-0.12, -0.12], [-0.12, 0.08], [0.12, 0.08], [0.12, -0.12]];

    #[test]
    fn held_out_positions_fill_each_quadrant_of_the_square() {
        let p = held_out(&TABLE_I, 30);
        assert_eq!(p.len(), 120);
        for q in &p {
            let [x, y] = q.offset;
            assert!(
                (-0.12..=0.12).contains(&x) && (-0.12..=0.08).contains(&y),
                "{q:?}"
            );
            // The quadrant's corner is the training condition of the same index.
            let corner = TABLE_I[q.group];
            assert_eq!(x < 0.0, corner[0] < 0.0, "{q:?}");
            assert_eq!(y < -0.02, corner[1] < 0.0, "{q:?}");
        }
        for g in 0..4 {
            assert_eq!(p.iter().filter(|q| q.group == g).count(), 30);
        }
        assert_eq!(p, held_out(&TABLE_I, 30), "the draws are fixed");
    }

    #[test]
    fn positions_around_a_condition_stay_within_the_radius() {
        let p = around(&TABLE_I, 50, 0.03);
        assert_eq!(p.len(), 200);
        for q in &p {
            let c = TABLE_I[q.group];
            assert!((q.offset[0] - c[0]).abs() <= 0.03 && (q.offset[1] - c[1]).abs() <= 0.03);
        }
        // Not all at the centre: the spread is a real one.
        let spread = p
            .iter()
            .map(|q| (q.offset[0] - TABLE_I[q.group][0]).abs())
            .fold(0.0, f64::max);
        assert!(spread > 0.02, "{spread}");
    }
}
