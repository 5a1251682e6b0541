//! Central finite-difference checks of a [`Cost`]'s analytic derivatives (tests only).

use super::{Cost, CostDerivatives};

/// Largest error of the analytic derivatives of `cost` at (x, u) against central differences:
/// ℓx, ℓu against differences of ℓ; ℓxx, ℓuu, ℓux against differences of the analytic ℓx, ℓu
/// (which the first check ties to ℓ). Errors are relative to max(1, |value|).
pub fn max_derivative_error(cost: &dyn Cost, x: &[f64], u: &[f64], to_go: usize) -> f64 {
    let (dx, du) = cost.dims();
    let n = dx + du;
    let h = 1e-5;
    let mut d = CostDerivatives::new(dx, du);
    cost.derivatives(x, u, to_go, &mut d);
    let mut worst: f64 = (d.l - cost.value(x, u, to_go)).abs() / d.l.abs().max(1.0);
    let grad = |z: &[f64], out: &mut CostDerivatives| {
        cost.derivatives(&z[..dx], &z[dx..], to_go, out);
        let mut g = out.lx.clone();
        g.extend_from_slice(&out.lu);
        g
    };
    let z0: Vec<f64> = x.iter().chain(u).copied().collect();
    let analytic_g = grad(&z0, &mut d.clone());
    // Full analytic Hessian over z = [x; u].
    let mut hess = vec![0.0; n * n];
    for i in 0..dx {
        for j in 0..dx {
            hess[i * n + j] = d.lxx[i * dx + j];
        }
    }
    for i in 0..du {
        for j in 0..du {
            hess[(dx + i) * n + dx + j] = d.luu[i * du + j];
        }
        for j in 0..dx {
            hess[(dx + i) * n + j] = d.lux[i * dx + j];
            hess[j * n + dx + i] = d.lux[i * dx + j];
        }
    }
    let mut scratch = d.clone();
    for k in 0..n {
        let mut zp = z0.clone();
        let mut zm = z0.clone();
        zp[k] += h;
        zm[k] -= h;
        let fd = (cost.value(&zp[..dx], &zp[dx..], to_go)
            - cost.value(&zm[..dx], &zm[dx..], to_go))
            / (2.0 * h);
        worst = worst.max((fd - analytic_g[k]).abs() / analytic_g[k].abs().max(1.0));
        let gp = grad(&zp, &mut scratch);
        let gm = grad(&zm, &mut scratch);
        for i in 0..n {
            let fd2 = (gp[i] - gm[i]) / (2.0 * h);
            let a = hess[i * n + k];
            worst = worst.max((fd2 - a).abs() / a.abs().max(1.0));
        }
    }
    worst
}
