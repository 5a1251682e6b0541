//! Borrowed views of the LQR's inputs and outputs over flat row-major slices, and their checks.
//!
//! The passes read and write plain `&[f64]` / `&mut [f64]` in numpy index order, so arrays that
//! live elsewhere (for example in shared memory) can be handed in without conversion. The owned
//! types ([`LinearGaussianDynamics`], [`CostExpansion`], [`LinearGaussianController`]) convert
//! with `From`/`into()`.

use crate::cost::expansion::CostExpansion;
use crate::local::controller::LinearGaussianController;
use crate::local::lqr::error::LqrError;
use crate::model::dynamics::LinearGaussianDynamics;
use crate::shape::Shape;

/// Linear-Gaussian dynamics x_{t+1} ~ N(F_t [x_t; u_t] + f_t, Σ_t) and the initial state.
///
/// `fm` (T, dX, n), `fv` (T, dX), `dynsig` (T, dX, dX), `x0mu` (dX), `x0sigma` (dX, dX);
/// index T-1 of `fm`, `fv`, `dynsig` is not used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DynamicsRef<'a> {
    /// T, dX, dU.
    pub shape: Shape,
    /// F_t, (T, dX, n).
    pub fm: &'a [f64],
    /// f_t, (T, dX).
    pub fv: &'a [f64],
    /// Σ_t, (T, dX, dX).
    pub dynsig: &'a [f64],
    /// Mean of x_0, (dX).
    pub x0mu: &'a [f64],
    /// Covariance of x_0, (dX, dX).
    pub x0sigma: &'a [f64],
}

impl<'a> From<&'a LinearGaussianDynamics> for DynamicsRef<'a> {
    fn from(d: &'a LinearGaussianDynamics) -> Self {
        Self {
            shape: d.shape,
            fm: &d.fm,
            fv: &d.fv,
            dynsig: &d.dynsig,
            x0mu: &d.x0mu,
            x0sigma: &d.x0sigma,
        }
    }
}

impl DynamicsRef<'_> {
    /// Checks every array's length and that every value is finite.
    pub fn validate(&self) -> Result<(), LqrError> {
        let Shape { t, dx, .. } = self.shape;
        let n = self.shape.n();
        check("dynamics.fm", self.fm, &[t, dx, n])?;
        check("dynamics.fv", self.fv, &[t, dx])?;
        check("dynamics.dynsig", self.dynsig, &[t, dx, dx])?;
        check("dynamics.x0mu", self.x0mu, &[dx])?;
        check("dynamics.x0sigma", self.x0sigma, &[dx, dx])
    }
}

/// The per-step quadratic cost expansion ½ zᵀ C_t z + c_tᵀ z + cc_t, z = [x; u].
///
/// `cm` (T, n, n), `cv` (T, n), `cc` (T).
#[derive(Debug, Clone, Copy)]
pub struct CostRef<'a> {
    /// T, dX, dU.
    pub shape: Shape,
    /// C_t, (T, n, n).
    pub cm: &'a [f64],
    /// c_t, (T, n).
    pub cv: &'a [f64],
    /// Constant term, (T); not used by the passes, but checked.
    pub cc: &'a [f64],
}

impl<'a> From<&'a CostExpansion> for CostRef<'a> {
    fn from(c: &'a CostExpansion) -> Self {
        Self {
            shape: c.shape,
            cm: &c.cm,
            cv: &c.cv,
            cc: &c.cc,
        }
    }
}

impl CostRef<'_> {
    /// Checks every array's length and that every value is finite.
    pub fn validate(&self) -> Result<(), LqrError> {
        let Shape { t, .. } = self.shape;
        let n = self.shape.n();
        check("cost.cm", self.cm, &[t, n, n])?;
        check("cost.cv", self.cv, &[t, n])?;
        check("cost.cc", self.cc, &[t])
    }
}

/// A linear-Gaussian controller u_t ~ N(K_t x_t + k_t, C_t) with chol(C_t) (UPPER, C = cholᵀ chol)
/// and C_t⁻¹.
///
/// `gain` (T, dU, dX), `bias` (T, dU), `covar`, `chol_covar`, `inv_covar` (T, dU, dU).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerRef<'a> {
    /// T, dX, dU.
    pub shape: Shape,
    /// K_t, (T, dU, dX).
    pub gain: &'a [f64],
    /// k_t, (T, dU).
    pub bias: &'a [f64],
    /// C_t, (T, dU, dU).
    pub covar: &'a [f64],
    /// Upper Cholesky factor of C_t, (T, dU, dU).
    pub chol_covar: &'a [f64],
    /// C_t⁻¹, (T, dU, dU).
    pub inv_covar: &'a [f64],
}

impl<'a> From<&'a LinearGaussianController> for ControllerRef<'a> {
    fn from(c: &'a LinearGaussianController) -> Self {
        Self {
            shape: c.shape,
            gain: &c.gain,
            bias: &c.bias,
            covar: &c.covar,
            chol_covar: &c.chol_covar,
            inv_covar: &c.inv_covar,
        }
    }
}

impl<'a> From<&'a mut LinearGaussianController> for ControllerRef<'a> {
    fn from(c: &'a mut LinearGaussianController) -> Self {
        ControllerRef::from(&*c)
    }
}

impl ControllerRef<'_> {
    /// Checks every array's length and that every value is finite; `name` prefixes the array
    /// names in errors (for example `reference` gives `reference.gain`).
    pub fn validate(&self, name: ControllerRole) -> Result<(), LqrError> {
        let Shape { t, dx, du } = self.shape;
        let names = name.array_names();
        check(names[0], self.gain, &[t, du, dx])?;
        check(names[1], self.bias, &[t, du])?;
        check(names[2], self.covar, &[t, du, du])?;
        check(names[3], self.chol_covar, &[t, du, du])?;
        check(names[4], self.inv_covar, &[t, du, du])
    }
}

/// Which controller an error is about: it selects the array names errors report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ControllerRole {
    /// The reference controller of the KL term (the previous controller, or the global policy's
    /// linearisation for MDGPS).
    Reference,
    /// The controller being evaluated (forward pass, KL).
    New,
}

impl ControllerRole {
    fn array_names(self) -> [&'static str; 5] {
        match self {
            ControllerRole::Reference => [
                "reference.gain",
                "reference.bias",
                "reference.covar",
                "reference.chol_covar",
                "reference.inv_covar",
            ],
            ControllerRole::New => [
                "controller.gain",
                "controller.bias",
                "controller.covar",
                "controller.chol_covar",
                "controller.inv_covar",
            ],
        }
    }
}

/// Mutable slices a pass writes a controller into (same layout as [`ControllerRef`]).
#[derive(Debug)]
pub struct ControllerMut<'a> {
    /// T, dX, dU.
    pub shape: Shape,
    /// K_t, (T, dU, dX).
    pub gain: &'a mut [f64],
    /// k_t, (T, dU).
    pub bias: &'a mut [f64],
    /// C_t, (T, dU, dU).
    pub covar: &'a mut [f64],
    /// Upper Cholesky factor of C_t, (T, dU, dU).
    pub chol_covar: &'a mut [f64],
    /// C_t⁻¹, (T, dU, dU).
    pub inv_covar: &'a mut [f64],
}

impl<'a> From<&'a mut LinearGaussianController> for ControllerMut<'a> {
    fn from(c: &'a mut LinearGaussianController) -> Self {
        Self {
            shape: c.shape,
            gain: &mut c.gain,
            bias: &mut c.bias,
            covar: &mut c.covar,
            chol_covar: &mut c.chol_covar,
            inv_covar: &mut c.inv_covar,
        }
    }
}

impl ControllerMut<'_> {
    /// Checks every slice's length.
    pub fn check_lengths(&self) -> Result<(), LqrError> {
        let Shape { t, dx, du } = self.shape;
        check_len("output.gain", self.gain.len(), &[t, du, dx])?;
        check_len("output.bias", self.bias.len(), &[t, du])?;
        check_len("output.covar", self.covar.len(), &[t, du, du])?;
        check_len("output.chol_covar", self.chol_covar.len(), &[t, du, du])?;
        check_len("output.inv_covar", self.inv_covar.len(), &[t, du, du])
    }
}

/// Mutable slices dynamics are written into (same layout as [`DynamicsRef`]).
#[derive(Debug, PartialEq)]
pub struct DynamicsMut<'a> {
    /// T, dX, dU.
    pub shape: Shape,
    /// F_t, (T, dX, n).
    pub fm: &'a mut [f64],
    /// f_t, (T, dX).
    pub fv: &'a mut [f64],
    /// Σ_t, (T, dX, dX).
    pub dynsig: &'a mut [f64],
    /// Mean of x_0, (dX).
    pub x0mu: &'a mut [f64],
    /// Covariance of x_0, (dX, dX).
    pub x0sigma: &'a mut [f64],
}

/// The state-action marginals p(x_t, u_t) = N(μ_t, Σ_t) of a controller under some dynamics.
///
/// `mu` (T, n), `sigma` (T, n, n), z = [x; u].
#[derive(Debug, Clone, PartialEq)]
pub struct Marginals {
    /// T, dX, dU.
    pub shape: Shape,
    /// μ_t, (T, n).
    pub mu: Vec<f64>,
    /// Σ_t, (T, n, n).
    pub sigma: Vec<f64>,
}

impl Marginals {
    /// All-zero marginals of the given shape.
    pub fn zeros(shape: Shape) -> Self {
        let (t, n) = (shape.t, shape.n());
        Self {
            shape,
            mu: vec![0.0; t * n],
            sigma: vec![0.0; t * n * n],
        }
    }
}

/// Borrowed marginals (same layout as [`Marginals`]).
#[derive(Debug, Clone, Copy)]
pub struct MarginalsRef<'a> {
    /// T, dX, dU.
    pub shape: Shape,
    /// μ_t, (T, n).
    pub mu: &'a [f64],
    /// Σ_t, (T, n, n).
    pub sigma: &'a [f64],
}

impl<'a> From<&'a Marginals> for MarginalsRef<'a> {
    fn from(m: &'a Marginals) -> Self {
        Self {
            shape: m.shape,
            mu: &m.mu,
            sigma: &m.sigma,
        }
    }
}

impl MarginalsRef<'_> {
    /// Checks both arrays' lengths and that every value is finite.
    pub fn validate(&self) -> Result<(), LqrError> {
        let (t, n) = (self.shape.t, self.shape.n());
        check("marginals.mu", self.mu, &[t, n])?;
        check("marginals.sigma", self.sigma, &[t, n, n])
    }
}

/// Errors unless `got` (T, dX, dU) equals `expected`.
pub(crate) fn same_shape(what: &'static str, expected: Shape, got: Shape) -> Result<(), LqrError> {
    if expected == got {
        Ok(())
    } else {
        Err(LqrError::DimensionMismatch {
            what,
            expected: (expected.t, expected.dx, expected.du),
            got: (got.t, got.dx, got.du),
        })
    }
}

/// Errors unless `len` equals the product of `shape`.
pub(crate) fn check_len(array: &'static str, len: usize, shape: &[usize]) -> Result<(), LqrError> {
    if len == shape.iter().product::<usize>() {
        Ok(())
    } else {
        Err(LqrError::ShapeMismatch {
            array,
            expected: shape.to_vec(),
            got: len,
        })
    }
}

/// Checks the length of `data` against `shape`, then that every value is finite; the error
/// names the first non-finite entry by its numpy index.
pub(crate) fn check(array: &'static str, data: &[f64], shape: &[usize]) -> Result<(), LqrError> {
    check_len(array, data.len(), shape)?;
    // One fast pass; the search for the index only on failure.
    if all_finite(data) {
        return Ok(());
    }
    match data.iter().position(|v| !v.is_finite()) {
        Some(flat) => Err(LqrError::NonFinite {
            array,
            index: unravel(flat, shape),
            value: data[flat],
        }),
        None => Ok(()),
    }
}

/// The numpy index of flat (row-major) position `flat` in an array of shape `shape`.
fn unravel(mut flat: usize, shape: &[usize]) -> Vec<usize> {
    let mut index = vec![0; shape.len()];
    for (slot, &dim) in index.iter_mut().zip(shape).rev() {
        if dim > 0 {
            *slot = flat % dim;
            flat /= dim;
        }
    }
    index
}

/// Errors unless `value` is finite and positive.
pub(crate) fn positive(name: &'static str, value: f64) -> Result<(), LqrError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(LqrError::InvalidParameter {
            name,
            value,
            reason: "must be finite and > 0",
        })
    }
}

impl ControllerRef<'_> {
    /// An owned copy.
    pub fn to_owned(&self) -> LinearGaussianController {
        LinearGaussianController {
            shape: self.shape,
            gain: self.gain.to_vec(),
            bias: self.bias.to_vec(),
            covar: self.covar.to_vec(),
            chol_covar: self.chol_covar.to_vec(),
            inv_covar: self.inv_covar.to_vec(),
        }
    }

    /// Copies into an existing owned controller, reusing its allocations.
    pub fn write_into(&self, dst: &mut LinearGaussianController) {
        dst.shape = self.shape;
        assign(&mut dst.gain, self.gain);
        assign(&mut dst.bias, self.bias);
        assign(&mut dst.covar, self.covar);
        assign(&mut dst.chol_covar, self.chol_covar);
        assign(&mut dst.inv_covar, self.inv_covar);
    }
}

impl DynamicsRef<'_> {
    /// An owned copy.
    pub fn to_owned(&self) -> LinearGaussianDynamics {
        LinearGaussianDynamics {
            shape: self.shape,
            fm: self.fm.to_vec(),
            fv: self.fv.to_vec(),
            dynsig: self.dynsig.to_vec(),
            x0mu: self.x0mu.to_vec(),
            x0sigma: self.x0sigma.to_vec(),
        }
    }

    /// Copies into existing owned dynamics, reusing their allocations.
    pub fn write_into(&self, dst: &mut LinearGaussianDynamics) {
        dst.shape = self.shape;
        assign(&mut dst.fm, self.fm);
        assign(&mut dst.fv, self.fv);
        assign(&mut dst.dynsig, self.dynsig);
        assign(&mut dst.x0mu, self.x0mu);
        assign(&mut dst.x0sigma, self.x0sigma);
    }
}

/// Replaces the contents of `dst` with `src` (one memcpy; reuses the allocation).
fn assign(dst: &mut Vec<f64>, src: &[f64]) {
    dst.clear();
    dst.extend_from_slice(src);
}

/// Whether every value is finite: v · 0 is ±0 for finite v and NaN otherwise, summed in eight
/// independent lanes so that the loop vectorises (a single running sum is latency-bound).
pub(crate) fn all_finite(a: &[f64]) -> bool {
    let mut lanes = [0.0_f64; 8];
    let mut chunks = a.chunks_exact(8);
    for chunk in &mut chunks {
        for (lane, &v) in lanes.iter_mut().zip(chunk) {
            *lane += v * 0.0;
        }
    }
    let tail: f64 = chunks.remainder().iter().map(|&v| v * 0.0).sum();
    lanes.iter().sum::<f64>() + tail == 0.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unravel_is_row_major() {
        assert_eq!(unravel(0, &[2, 3, 4]), vec![0, 0, 0]);
        assert_eq!(unravel(23, &[2, 3, 4]), vec![1, 2, 3]);
        assert_eq!(unravel(13, &[2, 3, 4]), vec![1, 0, 1]);
    }

    #[test]
    fn check_names_the_entry() {
        let mut v = vec![1.0; 24];
        v[13] = f64::NAN;
        match check("a", &v, &[2, 3, 4]) {
            Err(LqrError::NonFinite { array, index, .. }) => {
                assert_eq!(array, "a");
                assert_eq!(index, vec![1, 0, 1]);
            }
            other => panic!("{other:?}"),
        }
        v[13] = f64::INFINITY;
        assert!(check("a", &v, &[2, 3, 4]).is_err());
        v[13] = 1e308;
        assert!(check("a", &v, &[2, 3, 4]).is_ok());
        assert!(matches!(
            check("a", &v, &[2, 3, 5]),
            Err(LqrError::ShapeMismatch { got: 24, .. })
        ));
    }
}
