//! Elastic weight consolidation: the anchors (θ_i, F_i, λ_i) of earlier tasks and their penalty
//! Σ_i (λ_i/2) (θ − θ_i)ᵀ diag(F_i + φ_i) (θ − θ_i), the second term of eq. 6. The floor φ_i
//! (0 in the paper's form) keeps parameters whose Fisher on D_i is exactly 0 (ReLU units dead
//! on every point of D_i, docs/design.md §6) from moving freely.

use crate::multiversion::multiversion;

/// What an anchor's per-parameter weight F_i measures (`[policy] importance`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Importance {
    /// The diagonal Fisher at θ_i on D_i (the paper's EWC).
    #[default]
    Fisher,
    /// Memory Aware Synapses: the mean |∂‖μθ‖²/∂θ| on D_i ([`crate::policy::mas`]).
    Mas,
    /// Synaptic Intelligence: each parameter's share of the loss decrease along task i's
    /// training path, over its squared movement ([`crate::policy::si`]).
    Si,
}

impl Importance {
    /// Its byte in the learner's state file.
    pub fn to_byte(self) -> u8 {
        match self {
            Importance::Fisher => 0,
            Importance::Mas => 1,
            Importance::Si => 2,
        }
    }

    /// The importance of a state file's byte.
    pub fn from_byte(b: u8) -> Option<Self> {
        match b {
            0 => Some(Importance::Fisher),
            1 => Some(Importance::Mas),
            2 => Some(Importance::Si),
            _ => None,
        }
    }
}

/// How the anchors of earlier tasks make the penalty (`[policy] consolidation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Consolidation {
    /// One term per earlier task, each pulling θ towards its own θ_i (eq. 6).
    #[default]
    Separate,
    /// Online EWC (Schwarz et al. 2018): one term at the last task's θ_{m−1}, weighted by the
    /// decayed sum F* = Σ_i γ^(m−1−i) λ_i (F_i + φ_i) of every earlier task's importance
    /// ([`online_anchor`]). θ_{m−1} was trained under the earlier tasks' penalty; the separate
    /// terms instead pull towards each θ_i (on seeds 1–10 they keep more tasks: docs/design.md §6).
    Online,
}

impl Consolidation {
    /// Its byte in the learner's state file.
    pub fn to_byte(self) -> u8 {
        match self {
            Consolidation::Separate => 0,
            Consolidation::Online => 1,
        }
    }

    /// The consolidation of a state file's byte.
    pub fn from_byte(b: u8) -> Option<Self> {
        match b {
            0 => Some(Consolidation::Separate),
            1 => Some(Consolidation::Online),
            _ => None,
        }
    }
}

/// Online EWC's one anchor over `anchors` (in task order): θ* = the last anchor's θ,
/// F* = Σ_i γ^(m−1−i) λ_i (F_i + φ_i) with m = `anchors.len()`, its λ 1 and floor 0, so that
/// [`ewc_penalty`] over it is (1/2) Σ_j F*_j (θ_j − θ*_j)². None when no anchor has λ_i > 0.
pub fn online_anchor(anchors: &[EwcAnchor], gamma: f64) -> Option<EwcAnchor> {
    let last = anchors.last()?;
    if anchors.iter().all(|a| a.lambda == 0.0) {
        return None;
    }
    let mut fisher = vec![0.0; last.theta.len()];
    for a in anchors {
        for (f, fa) in fisher.iter_mut().zip(&a.fisher) {
            *f = gamma * *f + a.lambda * (fa + a.floor);
        }
    }
    Some(EwcAnchor {
        theta: last.theta.clone(),
        fisher,
        lambda: 1.0,
        floor: 0.0,
    })
}

/// What task i leaves behind for later tasks: its trained parameters θ_i, the diagonal of its
/// Fisher information F_i at θ_i (same order as θ, see [`crate::policy::mlp`]) and its weight λ_i.
#[derive(Debug, Clone, PartialEq)]
pub struct EwcAnchor {
    /// θ_i.
    pub theta: Vec<f64>,
    /// diag F_i.
    pub fisher: Vec<f64>,
    /// λ_i (0 under Policy1).
    pub lambda: f64,
    /// φ_i, added to every entry of diag F_i in the penalty (0: the paper's form).
    pub floor: f64,
}

/// Σ_i (λ_i/2) Σ_j (F_ij + φ_i) (θ_j − θ_ij)²; adds its gradient to `grad`
/// if given. Anchors with λ_i = 0 are skipped.
///
/// The gradient is added element by element, anchor after anchor; each anchor's sum runs over
/// [`LANES`] interleaved partial sums, added in order at the end, so that one pass over the
/// parameters vectorises. On x86-64 CPUs with AVX-512 or AVX2 that pass runs in wider registers
/// with the same per-element arithmetic (no fused multiply-adds), so the gradient and the value
/// are bit-identical on every path.
pub fn ewc_penalty(theta: &[f64], anchors: &[EwcAnchor], mut grad: Option<&mut [f64]>) -> f64 {
    let mut value = 0.0;
    for a in anchors.iter().filter(|a| a.lambda != 0.0) {
        let sum = match grad.as_deref_mut() {
            Some(g) => penalise(theta, a, g),
            None => weighted_squares(theta, a),
        };
        value += 0.5 * a.lambda * sum;
    }
    value
}

/// Partial sums of an anchor's Σ_j (F_j + φ) (θ_j − θ_ij)².
const LANES: usize = 8;

multiversion!(
    /// Adds anchor `a`'s gradient λ (F + φ) ⊙ (θ − θ_a) to `g`; returns
    /// Σ_j (F_j + φ) (θ_j − θ_aj)².
    fn penalise(theta: &[f64], a: &EwcAnchor, g: &mut [f64]) -> f64 => penalise_elements,
        ["avx512f" => penalise_avx512, "avx2" => penalise_avx2]
);

/// [`penalise`]'s pass, inlined into each instruction-set variant below.
#[inline(always)]
fn penalise_elements(theta: &[f64], a: &EwcAnchor, g: &mut [f64]) -> f64 {
    let n = theta
        .len()
        .min(a.theta.len())
        .min(a.fisher.len())
        .min(g.len());
    let whole = n - n % LANES;
    let (lambda, floor) = (a.lambda, a.floor);
    let mut lanes = [0.0; LANES];
    for (((t, t0), f), g) in theta[..whole]
        .chunks_exact(LANES)
        .zip(a.theta[..whole].chunks_exact(LANES))
        .zip(a.fisher[..whole].chunks_exact(LANES))
        .zip(g[..whole].chunks_exact_mut(LANES))
    {
        for l in 0..LANES {
            let d = t[l] - t0[l];
            let fd = (f[l] + floor) * d;
            g[l] += lambda * fd;
            lanes[l] += fd * d;
        }
    }
    let mut tail = 0.0;
    for j in whole..n {
        let d = theta[j] - a.theta[j];
        let fd = (a.fisher[j] + floor) * d;
        g[j] += lambda * fd;
        tail += fd * d;
    }
    lanes.iter().sum::<f64>() + tail
}

/// Σ_j (F_j + φ) (θ_j − θ_aj)², summed as [`penalise`] sums it.
fn weighted_squares(theta: &[f64], a: &EwcAnchor) -> f64 {
    let mut scratch = vec![0.0; theta.len()];
    penalise_elements(theta, a, &mut scratch)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_online_anchor_decays_the_earlier_importances_and_sits_at_the_last_theta() {
        let anchor = |theta: Vec<f64>, fisher: Vec<f64>, lambda, floor| EwcAnchor {
            theta,
            fisher,
            lambda,
            floor,
        };
        let anchors = [
            anchor(vec![1.0, 2.0], vec![4.0, 0.0], 2.0, 0.5),
            anchor(vec![3.0, -1.0], vec![1.0, 3.0], 1.0, 0.0),
        ];
        // F* = γ λ_1 (F_1 + φ_1) + λ_2 F_2 = 0.5 · 2 · [4.5, 0.5] + [1, 3] = [5.5, 3.5]
        let online = online_anchor(&anchors, 0.5).unwrap();
        assert_eq!(online.theta, vec![3.0, -1.0]);
        assert_eq!(online.fisher, vec![5.5, 3.5]);
        assert_eq!((online.lambda, online.floor), (1.0, 0.0));
        // Its penalty: ½ (5.5 · 1² + 3.5 · 2²) at θ = [4, 1].
        let v = ewc_penalty(&[4.0, 1.0], &[online], None);
        assert!((v - 0.5 * (5.5 + 14.0)).abs() < 1e-15);
        // With γ = 1 the importances add up undecayed; with every λ 0 there is no term.
        assert_eq!(
            online_anchor(&anchors, 1.0).unwrap().fisher,
            vec![10.0, 4.0]
        );
        let zero = anchors.clone().map(|a| EwcAnchor { lambda: 0.0, ..a });
        assert_eq!(online_anchor(&zero, 1.0), None);
        assert_eq!(online_anchor(&[], 1.0), None);
    }

    #[test]
    fn the_floor_adds_to_every_fisher_entry_and_the_gradient_matches_differences() {
        let a = EwcAnchor {
            theta: vec![0.5, -1.0, 2.0],
            fisher: vec![0.0, 3.0, 0.5],
            lambda: 2.0,
            floor: 0.25,
        };
        let theta = [1.5, -0.5, 2.0];
        let anchors = [a];
        // λ/2 Σ (F + φ) Δ² = 1 · (0.25 · 1 + 3.25 · 0.25 + 0) = 1.0625
        let mut grad = vec![0.0; 3];
        let v = ewc_penalty(&theta, &anchors, Some(&mut grad));
        assert!((v - 1.0625).abs() < 1e-15);
        assert!((ewc_penalty(&theta, &anchors, None) - v).abs() < 1e-15);
        for j in 0..3 {
            let (mut p, mut m) = (theta, theta);
            p[j] += 1e-6;
            m[j] -= 1e-6;
            let fd = (ewc_penalty(&p, &anchors, None) - ewc_penalty(&m, &anchors, None)) / 2e-6;
            assert!((fd - grad[j]).abs() < 1e-8, "{j}: {fd} vs {}", grad[j]);
        }
        // A zero-Fisher parameter is held by the floor alone.
        assert!(grad[0] > 0.0);
    }

    #[test]
    fn every_path_gives_the_plain_gradient_bits_and_the_sum_to_rounding() {
        let n = 1003; // not a multiple of the lanes
        let a = EwcAnchor {
            theta: (0..n).map(|j| (j as f64 * 0.11).cos()).collect(),
            fisher: (0..n).map(|j| (j % 7) as f64 * 0.5).collect(),
            lambda: 0.3,
            floor: 0.1,
        };
        let theta: Vec<f64> = (0..n).map(|j| (j as f64 * 0.37).sin()).collect();
        let start: Vec<f64> = (0..n).map(|j| j as f64 * 1e-3).collect();
        // The element-by-element form, summed in order.
        let mut plain_g = start.clone();
        let mut plain = 0.0;
        for j in 0..n {
            let fd = (a.fisher[j] + a.floor) * (theta[j] - a.theta[j]);
            plain_g[j] += a.lambda * fd;
            plain += fd * (theta[j] - a.theta[j]);
        }
        let mut g = start.clone();
        let v = penalise_elements(&theta, &a, &mut g);
        assert!((v - plain).abs() < 1e-12 * plain, "{v} vs {plain}");
        assert_eq!(bits(&g), bits(&plain_g));
        assert_eq!(weighted_squares(&theta, &a).to_bits(), v.to_bits());
        let mut dispatched = start.clone();
        assert_eq!(penalise(&theta, &a, &mut dispatched).to_bits(), v.to_bits());
        assert_eq!(bits(&dispatched), bits(&g));
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                let mut wide = start.clone();
                // SAFETY: the CPU supports AVX-512F (checked just above).
                let w = unsafe { penalise_avx512(&theta, &a, &mut wide) };
                assert_eq!((w.to_bits(), bits(&wide)), (v.to_bits(), bits(&g)));
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                let mut wide = start.clone();
                // SAFETY: the CPU supports AVX2 (checked just above).
                let w = unsafe { penalise_avx2(&theta, &a, &mut wide) };
                assert_eq!((w.to_bits(), bits(&wide)), (v.to_bits(), bits(&g)));
            }
        }
    }

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }
}
