//! Checking sample arrays and assembling transition points [x_t; u_t; x_{t+1}] from them.

use super::error::DynamicsError;
use crate::shape::Shape;

/// Checks that `x` is (n, T, dX) and `u` is (n, T, dU), that the shape is usable (T ≥ 2,
/// dX ≥ 1) and that every entry is finite. The first offending entry is named.
pub(crate) fn check_samples(
    x: &[f64],
    u: &[f64],
    shape: Shape,
    n: usize,
) -> Result<(), DynamicsError> {
    if shape.t < 2 {
        return Err(DynamicsError::InvalidShape {
            shape,
            reason: "the horizon T must be at least 2 (a transition needs x_t and x_{t+1})",
        });
    }
    if shape.dx == 0 {
        return Err(DynamicsError::InvalidShape {
            shape,
            reason: "the state dimension dX must be at least 1",
        });
    }
    check_array("X", x, n, shape.t, shape.dx)?;
    check_array("U", u, n, shape.t, shape.du)?;
    Ok(())
}

fn check_array(
    name: &'static str,
    a: &[f64],
    n: usize,
    t: usize,
    dim: usize,
) -> Result<(), DynamicsError> {
    let expected = n * t * dim;
    if a.len() != expected {
        return Err(DynamicsError::Length {
            array: name,
            layout: format!("(N, T, d) = ({n}, {t}, {dim})"),
            expected,
            actual: a.len(),
        });
    }
    if let Some(pos) = a.iter().position(|v| !v.is_finite()) {
        return Err(DynamicsError::NonFinite {
            array: name,
            sample: pos / (t * dim),
            t: (pos / dim) % t,
            entry: pos % dim,
            value: a[pos],
        });
    }
    Ok(())
}

/// Writes the transition point [x_t; u_t; x_{t+1}] of sample `s` (length D = 2 dX + dU) into
/// `out`.
#[inline]
pub(crate) fn transition_point(
    x: &[f64],
    u: &[f64],
    shape: Shape,
    s: usize,
    t: usize,
    out: &mut [f64],
) {
    let (tt, dx, du) = (shape.t, shape.dx, shape.du);
    let xo = (s * tt + t) * dx;
    let uo = (s * tt + t) * du;
    out[..dx].copy_from_slice(&x[xo..xo + dx]);
    out[dx..dx + du].copy_from_slice(&u[uo..uo + du]);
    out[dx + du..2 * dx + du].copy_from_slice(&x[xo + dx..xo + 2 * dx]);
}
