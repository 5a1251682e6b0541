//! Payload layouts: lengths from (T, dX, dU), and named sub-slices of a payload without copying.
//!
//! Every layout is the owned type's fields in their declared order, each flat row-major, so a
//! copy between an owned value and a loaned sample is one `memcpy` per field:
//!
//! | layout | parts, in order | owned type |
//! |---|---|---|
//! | trajectory | xs (T·dX), us (T·dU), costs (T) | [`Trajectory`] |
//! | controller | gain K (T·dU·dX), bias k (T·dU), covar, chol_covar, inv_covar (T·dU·dU each) | [`LinearGaussianController`] |
//! | dynamics | fm (T·dX·(dX+dU)), fv (T·dX), dynsig (T·dX·dX), x0mu (dX), x0sigma (dX·dX) | [`LinearGaussianDynamics`] |
//! | vector | θ or diag F, length in the header | `[f64]` |
//!
//! The policy linearisation of MDGPS uses the controller layout. Lengths are computed with
//! checked arithmetic: dimensions read from a header can never overflow into a wrong length.

use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::local::lqr::ControllerMut;
use smtgps_shared::local::trajectory::{Trajectory, TrajectoryBuffers};
use smtgps_shared::model::dynamics::LinearGaussianDynamics;
use smtgps_shared::shape::Shape;

use super::header::MessageKind;
use crate::error::MessageError;

/// The layout of a slice payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Layout {
    /// xs, us, costs.
    Trajectory,
    /// K, k, covar, chol, inv.
    Controller,
    /// fm, fv, dynsig, x0mu, x0sigma.
    Dynamics,
    /// A vector whose length is given in the header (θ, diag F).
    Vector,
}

impl Layout {
    /// The layout of a message kind (None for fixed-size messages).
    pub fn of(kind: MessageKind) -> Option<Layout> {
        match kind {
            MessageKind::Trajectory => Some(Layout::Trajectory),
            MessageKind::Controller | MessageKind::PolicyLinearisation => Some(Layout::Controller),
            MessageKind::Dynamics => Some(Layout::Dynamics),
            MessageKind::Policy | MessageKind::Fisher => Some(Layout::Vector),
            _ => None,
        }
    }

    /// The layout's name.
    pub fn name(self) -> &'static str {
        match self {
            Layout::Trajectory => "trajectory",
            Layout::Controller => "controller",
            Layout::Dynamics => "dynamics",
            Layout::Vector => "vector",
        }
    }

    /// The payload length for `shape` (None for [`Layout::Vector`], whose length is free, or on
    /// overflow).
    pub fn checked_len(self, shape: Shape) -> Option<usize> {
        let (t, dx, du) = (shape.t, shape.dx, shape.du);
        let m = |a: usize, b: usize| a.checked_mul(b);
        match self {
            Layout::Trajectory => m(t, dx)?.checked_add(m(t, du)?)?.checked_add(t),
            Layout::Controller => {
                let tuu = m(m(t, du)?, du)?;
                m(m(t, du)?, dx)?
                    .checked_add(m(t, du)?)?
                    .checked_add(m(tuu, 3)?)
            }
            Layout::Dynamics => {
                let n = dx.checked_add(du)?;
                m(m(t, dx)?, n)?
                    .checked_add(m(t, dx)?)?
                    .checked_add(m(m(t, dx)?, dx)?)?
                    .checked_add(dx)?
                    .checked_add(m(dx, dx)?)
            }
            Layout::Vector => None,
        }
    }
}

/// T·dX + T·dU + T.
pub fn trajectory_len(shape: Shape) -> usize {
    shape.t * (shape.dx + shape.du + 1)
}

/// T·dU·dX + T·dU + 3·T·dU·dU.
pub fn controller_len(shape: Shape) -> usize {
    let (t, dx, du) = (shape.t, shape.dx, shape.du);
    t * du * dx + t * du + 3 * t * du * du
}

/// T·dX·(dX+dU) + T·dX + T·dX·dX + dX + dX·dX.
pub fn dynamics_len(shape: Shape) -> usize {
    let (t, dx, n) = (shape.t, shape.dx, shape.n());
    t * dx * n + t * dx + t * dx * dx + dx + dx * dx
}

fn check(
    layout: &'static str,
    part: &'static str,
    got: usize,
    expected: usize,
) -> Result<(), MessageError> {
    if got == expected {
        Ok(())
    } else {
        Err(MessageError::Layout {
            layout,
            part,
            got,
            expected,
        })
    }
}

/// The whole payload's length for `shape`, or `usize::MAX` (which no slice of f64 has) where
/// the dimensions overflow: a splitter then refuses the slice instead of wrapping around to a
/// length that matches and splitting past its end.
fn whole(layout: Layout, shape: Shape) -> usize {
    layout.checked_len(shape).unwrap_or(usize::MAX)
}

/// Errors unless a payload of `len` f64 is the whole of `layout` for `shape`.
fn check_whole(layout: Layout, len: usize, shape: Shape) -> Result<(), MessageError> {
    check(layout.name(), "whole", len, whole(layout, shape))
}

/// The named fields of an owned value in layout order, after checking each one's length
/// against `lens` (the layout's part lengths for the value's shape).
fn checked_parts<'a, const N: usize>(
    layout: Layout,
    fields: [(&'static str, &'a [f64]); N],
    lens: [usize; N],
) -> Result<[&'a [f64]; N], MessageError> {
    for ((part, field), expected) in fields.iter().zip(lens) {
        check(layout.name(), part, field.len(), expected)?;
    }
    Ok(fields.map(|(_, field)| field))
}

/// Copies each of `src` into the part of `dst` at the same place (one memcpy each; the
/// lengths were checked by [`checked_parts`] and the view's split).
fn copy_parts<const N: usize>(dst: [&mut [f64]; N], src: [&[f64]; N]) {
    for (d, s) in dst.into_iter().zip(src) {
        d.copy_from_slice(s);
    }
}

/// Splits `s` at the given part lengths (which must sum to `s.len()`, checked by the caller).
fn split_parts<const N: usize>(mut s: &[f64], lens: [usize; N]) -> [&[f64]; N] {
    let mut out: [&[f64]; N] = [&[]; N];
    for (o, n) in out.iter_mut().zip(lens) {
        let (head, tail) = s.split_at(n);
        *o = head;
        s = tail;
    }
    out
}

fn split_parts_mut<const N: usize>(mut s: &mut [f64], lens: [usize; N]) -> [&mut [f64]; N] {
    let mut out: [&mut [f64]; N] = core::array::from_fn(|_| Default::default());
    for (o, n) in out.iter_mut().zip(lens) {
        let (head, tail) = core::mem::take(&mut s).split_at_mut(n);
        *o = head;
        s = tail;
    }
    out
}

/// Replaces the contents of `dst` with `src` (one memcpy; reuses the allocation).
fn assign(dst: &mut Vec<f64>, src: &[f64]) {
    dst.clear();
    dst.extend_from_slice(src);
}

fn check_shape(layout: &'static str, got: Shape, expected: Shape) -> Result<(), MessageError> {
    for (part, g, e) in [
        ("T", got.t, expected.t),
        ("dX", got.dx, expected.dx),
        ("dU", got.du, expected.du),
    ] {
        if g != e {
            return Err(MessageError::Layout {
                layout,
                part,
                got: g,
                expected: e,
            });
        }
    }
    Ok(())
}

/// Copies an owned value of the same shape into a mutable payload view (one memcpy per field):
/// for writing an owned trajectory, controller or dynamics into a loaned sample.
pub trait CopyIn<T> {
    /// Copies `src` in; a shape other than the view's is a [`MessageError::Layout`].
    fn copy_from(&mut self, src: &T) -> Result<(), MessageError>;
}

/// For the layout `$layout` of the owned `$owned` (`$what` in docs and errors), its `$n` parts
/// `$part` in layout order, of the lengths `$lens(shape)`: `$split` and `$split_mut`, a payload
/// split into the views `$view` and `$view_mut` (no copy); `$parts`, the owned value's fields in
/// layout order, lengths checked; and the [`CopyIn`] of `$owned` into `$view_mut`.
macro_rules! layout_views {
    (
        $layout:ident, $what:literal, $owned:ty, $owned_doc:literal,
        $view:ident, $view_mut:ident, $split:ident, $split_mut:ident, $parts:ident,
        $lens:ident, [$($part:ident),+; $n:literal], $parts_doc:literal
    ) => {
        #[doc = concat!("Splits a ", $what, " payload of `shape` into ", $parts_doc, " (no copy).")]
        pub fn $split(s: &[f64], shape: Shape) -> Result<$view<'_>, MessageError> {
            check_whole(Layout::$layout, s.len(), shape)?;
            let [$($part),+] = split_parts(s, $lens(shape));
            Ok($view { shape, $($part),+ })
        }

        #[doc = concat!("Splits a ", $what, " payload of `shape` for writing in place.")]
        pub fn $split_mut(s: &mut [f64], shape: Shape) -> Result<$view_mut<'_>, MessageError> {
            check_whole(Layout::$layout, s.len(), shape)?;
            let [$($part),+] = split_parts_mut(s, $lens(shape));
            Ok($view_mut { shape, $($part),+ })
        }

        #[doc = concat!(
            "The fields of ", $owned_doc, " in layout order, after checking their lengths."
        )]
        pub fn $parts(v: &$owned) -> Result<[&[f64]; $n], MessageError> {
            checked_parts(
                Layout::$layout,
                [$((stringify!($part), &v.$part)),+],
                $lens(v.shape),
            )
        }

        impl CopyIn<$owned> for $view_mut<'_> {
            fn copy_from(&mut self, src: &$owned) -> Result<(), MessageError> {
                check_shape($what, src.shape, self.shape)?;
                let src = $parts(src)?;
                copy_parts([$(&mut *self.$part),+], src);
                Ok(())
            }
        }
    };
}

// ---------------------------------------------------------------------------------------------
// Trajectory

fn trajectory_parts_len(shape: Shape) -> [usize; 3] {
    [shape.t * shape.dx, shape.t * shape.du, shape.t]
}

layout_views!(
    Trajectory, "trajectory", Trajectory, "an owned trajectory",
    TrajectorySlices, TrajectoryBuffers, split_trajectory, split_trajectory_mut, trajectory_parts,
    trajectory_parts_len, [xs, us, costs; 3], "xs, us, costs"
);

/// A trajectory payload, read in place.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectorySlices<'a> {
    /// T, dX, dU.
    pub shape: Shape,
    /// States, (T, dX).
    pub xs: &'a [f64],
    /// Commanded actions, (T, dU).
    pub us: &'a [f64],
    /// Per-step costs, (T).
    pub costs: &'a [f64],
}

impl TrajectorySlices<'_> {
    /// An owned copy.
    pub fn to_owned(&self) -> Trajectory {
        Trajectory {
            shape: self.shape,
            xs: self.xs.to_vec(),
            us: self.us.to_vec(),
            costs: self.costs.to_vec(),
        }
    }

    /// Copies into an existing owned trajectory, reusing its allocations.
    pub fn write_into(&self, dst: &mut Trajectory) {
        dst.shape = self.shape;
        assign(&mut dst.xs, self.xs);
        assign(&mut dst.us, self.us);
        assign(&mut dst.costs, self.costs);
    }

    /// Σ_t ℓ(x_t, u_t).
    pub fn total_cost(&self) -> f64 {
        self.costs.iter().sum()
    }
}

// ---------------------------------------------------------------------------------------------
// Controller

fn controller_parts_len(shape: Shape) -> [usize; 5] {
    let (t, dx, du) = (shape.t, shape.dx, shape.du);
    [t * du * dx, t * du, t * du * du, t * du * du, t * du * du]
}

/// A controller payload (or a policy linearisation), read in place: the LQR's own view, so a
/// received controller feeds `lqr::update` without conversion.
pub type ControllerSlices<'a> = smtgps_shared::local::lqr::ControllerRef<'a>;

layout_views!(
    Controller, "controller", LinearGaussianController, "an owned controller",
    ControllerSlices, ControllerMut, split_controller, split_controller_mut, controller_parts,
    controller_parts_len, [gain, bias, covar, chol_covar, inv_covar; 5], "K, k, covar, chol, inv"
);

// ---------------------------------------------------------------------------------------------
// Dynamics

fn dynamics_parts_len(shape: Shape) -> [usize; 5] {
    let (t, dx, n) = (shape.t, shape.dx, shape.n());
    [t * dx * n, t * dx, t * dx * dx, dx, dx * dx]
}

/// A dynamics payload, read in place: the LQR's own view, so received dynamics feed
/// `lqr::update` without conversion.
pub type DynamicsSlices<'a> = smtgps_shared::local::lqr::DynamicsRef<'a>;

/// A dynamics payload, written in place (the layout of [`DynamicsSlices`]).
pub type DynamicsSlicesMut<'a> = smtgps_shared::local::lqr::DynamicsMut<'a>;

layout_views!(
    Dynamics, "dynamics", LinearGaussianDynamics, "owned dynamics",
    DynamicsSlices, DynamicsSlicesMut, split_dynamics, split_dynamics_mut, dynamics_parts,
    dynamics_parts_len, [fm, fv, dynsig, x0mu, x0sigma; 5], "fm, fv, dynsig, x0mu, x0sigma"
);

#[cfg(test)]
mod tests {
    use super::*;

    fn ramp(n: usize) -> Vec<f64> {
        (0..n).map(|i| i as f64).collect()
    }

    /// Dimensions whose products wrap around to the slice's length (0 here: 2³² · 2³² = 2⁶⁴)
    /// are refused, not split past the slice's end.
    #[test]
    fn dimensions_that_overflow_are_refused() {
        let big = 1usize << 32;
        let empty: &[f64] = &[];
        let mut none: Vec<f64> = Vec::new();
        // t (dX + dU + 1) = 2⁶⁴ ≡ 0.
        let s = Shape::new(big, big - 2, 1);
        assert!(split_trajectory(empty, s).is_err());
        assert!(split_trajectory_mut(&mut none, s).is_err());
        // t dU dX + t dU + 3 t dU² with t = 2³², dU = 2³², dX = 0: 2⁶⁴ (1 + 3 · 2³²) ≡ 0.
        let s = Shape::new(big, 0, big);
        assert!(split_controller(empty, s).is_err());
        assert!(split_controller_mut(&mut none, s).is_err());
        // dX = 2⁶⁴ − 1 ≡ −1, dU = 1: t dX (dX + dU) + t dX + t dX² + dX + dX² ≡ 0 + −t + t + −1 + 1.
        let s = Shape::new(5, usize::MAX, 1);
        assert!(split_dynamics(empty, s).is_err());
        assert!(split_dynamics_mut(&mut none, s).is_err());
    }

    #[test]
    fn lengths_match_the_owned_types() {
        let shape = Shape::new(5, 3, 2);
        let c = LinearGaussianController::zero(shape, 1.0);
        let total: usize = controller_parts(&c).unwrap().iter().map(|p| p.len()).sum();
        assert_eq!(total, controller_len(shape));
        let d = LinearGaussianDynamics::zeros(shape);
        let total: usize = dynamics_parts(&d).unwrap().iter().map(|p| p.len()).sum();
        assert_eq!(total, dynamics_len(shape));
        for (layout, len) in [
            (Layout::Trajectory, trajectory_len(shape)),
            (Layout::Controller, controller_len(shape)),
            (Layout::Dynamics, dynamics_len(shape)),
        ] {
            assert_eq!(layout.checked_len(shape), Some(len));
        }
        let huge = Shape::new(usize::MAX / 2, 3, 2);
        assert_eq!(Layout::Dynamics.checked_len(huge), None);
    }

    #[test]
    fn split_is_in_field_order_and_in_place() {
        let shape = Shape::new(4, 3, 2);
        let s = ramp(dynamics_len(shape));
        let d = split_dynamics(&s, shape).unwrap();
        assert_eq!(d.fm.as_ptr(), s.as_ptr());
        assert_eq!(d.fv[0], (4 * 3 * 5) as f64);
        assert_eq!(*d.x0sigma.last().unwrap(), (s.len() - 1) as f64);
        let owned = d.to_owned();
        let mut back = vec![0.0; s.len()];
        split_dynamics_mut(&mut back, shape)
            .unwrap()
            .copy_from(&owned)
            .unwrap();
        assert_eq!(back, s);
        assert!(matches!(
            split_dynamics(&s[1..], shape),
            Err(MessageError::Layout { .. })
        ));
    }

    #[test]
    fn copy_from_refuses_another_shape() {
        let c = LinearGaussianController::zero(Shape::new(3, 2, 1), 1.0);
        let mut buf = vec![0.0; controller_len(Shape::new(3, 2, 2))];
        let mut m = split_controller_mut(&mut buf, Shape::new(3, 2, 2)).unwrap();
        assert!(matches!(
            m.copy_from(&c),
            Err(MessageError::Layout { part: "dU", .. })
        ));
    }
}
