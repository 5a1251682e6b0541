//! The reference cases load and have the documented layout.
mod common;
use common::Case;
use smtgps_shared::shape::Shape;

#[test]
fn reference_cases_have_documented_shapes() {
    let Some(c) = Case::load("lqr_pend") else {
        return;
    };
    let Shape { t, dx, du } = c.dims();
    assert_eq!(c.shape("Fm"), &[t, dx, dx + du]);
    assert_eq!(c.shape("K"), &[t, du, dx]);
    let Some(d) = Case::load("dyn_pend_N5") else {
        return;
    };
    let n = d.scalar("N") as usize;
    assert_eq!(
        d.shape("X"),
        &[n, d.scalar("T") as usize, d.scalar("dX") as usize]
    );
    assert!(d.has("gmm_cidx"));
}
