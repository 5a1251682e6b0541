//! The global policy π_θ(u|o) = N(μθ(o), Σ) as a controller a sampler can run.

use crate::model::features::Features;
use crate::policy::error::{PolicyError, check_dimensions};
use crate::policy::mlp::MlpLayout;
use crate::policy::normalize::Normalization;

/// π_θ: the network μθ behind the fixed observation normalisation, with the diagonal policy
/// covariance Σ = diag(variance). Holds its own scratch, so [`Self::act`] does not allocate.
#[derive(Debug, Clone, PartialEq)]
pub struct GlobalPolicy {
    features: Features,
    d_state: usize,
    layout: MlpLayout,
    theta: Vec<f64>,
    /// θ's weights transposed (`MlpLayout::transposed_weights`), for the fast single-point pass.
    transposed: Vec<f64>,
    normalization: Normalization,
    variance: Vec<f64>,
    std: Vec<f64>,
    phi: Vec<f64>,
    obs: Vec<f64>,
    a: Vec<f64>,
    b: Vec<f64>,
}

impl GlobalPolicy {
    /// A policy from its parts, its network seeing `features` of a `d_state`-entry state;
    /// checks lengths, finiteness and variance > 0.
    pub fn new(
        features: Features,
        d_state: usize,
        layout: MlpLayout,
        theta: Vec<f64>,
        normalization: Normalization,
        variance: Vec<f64>,
    ) -> Result<Self, PolicyError> {
        check_dimensions(&[
            (
                "policy network inputs (the features of the state)",
                layout.n_inputs(),
                features.dim(d_state),
            ),
            ("policy theta length", theta.len(), layout.n_params()),
            (
                "policy normalization.scale length",
                normalization.scale.len(),
                layout.n_inputs(),
            ),
            (
                "policy normalization.bias length",
                normalization.bias.len(),
                layout.n_inputs(),
            ),
            ("policy variance length", variance.len(), layout.n_outputs()),
        ])?;
        crate::policy::error::check_finite("policy theta", &theta, theta.len())?;
        crate::policy::error::check_finite("policy variance", &variance, variance.len())?;
        if let Some(index) = variance.iter().position(|v| *v <= 0.0) {
            return Err(PolicyError::NonPositivePrecision {
                point: 0,
                index,
                value: variance[index],
            });
        }
        Ok(Self::from_parts(
            features,
            d_state,
            layout,
            theta,
            normalization,
            variance,
        ))
    }

    pub(crate) fn from_parts(
        features: Features,
        d_state: usize,
        layout: MlpLayout,
        theta: Vec<f64>,
        normalization: Normalization,
        variance: Vec<f64>,
    ) -> Self {
        let width = layout.max_width();
        Self {
            std: variance.iter().map(|v| v.sqrt()).collect(),
            phi: vec![0.0; layout.n_inputs()],
            obs: vec![0.0; layout.n_inputs()],
            features,
            d_state,
            a: vec![0.0; width],
            b: vec![0.0; width],
            transposed: layout.transposed_weights(&theta),
            layout,
            theta,
            normalization,
            variance,
        }
    }

    /// Observation dimension dO: the state the policy acts on (its features are computed
    /// inside).
    pub fn d_obs(&self) -> usize {
        self.d_state
    }

    /// The network's input features.
    pub fn features(&self) -> Features {
        self.features
    }

    /// Action dimension dU.
    pub fn du(&self) -> usize {
        self.layout.n_outputs()
    }

    /// The network's layout.
    pub fn layout(&self) -> &MlpLayout {
        &self.layout
    }

    /// θ.
    pub fn theta(&self) -> &[f64] {
        &self.theta
    }

    /// The observation normalisation.
    pub fn normalization(&self) -> &Normalization {
        &self.normalization
    }

    /// The diagonal of the policy covariance Σ.
    pub fn variance(&self) -> &[f64] {
        &self.variance
    }

    /// μθ(x) into `u` (dU). `x` has dO entries.
    pub fn mean_action(&mut self, x: &[f64], u: &mut [f64]) {
        self.features.map(x, &mut self.phi);
        self.normalization.apply(&self.phi, &mut self.obs);
        self.layout.forward_one_transposed(
            &self.theta,
            &self.transposed,
            &self.obs,
            u,
            &mut self.a,
            &mut self.b,
        );
    }

    /// u = μθ(x) + Σ^{1/2} ξ (Σ diagonal) written into `u` (dU); the mean action where `xi` is
    /// None. `x` has dO entries, `xi` dU. No allocation.
    pub fn act(&mut self, x: &[f64], xi: Option<&[f64]>, u: &mut [f64]) {
        self.mean_action(x, u);
        if let Some(xi) = xi {
            for ((u, s), e) in u.iter_mut().zip(&self.std).zip(xi) {
                *u += s * e;
            }
        }
    }
}

impl crate::local::trajectory::Actor for GlobalPolicy {
    fn dims(&self) -> (Option<usize>, usize, usize) {
        (None, self.d_state, self.layout.n_outputs())
    }

    fn act(&mut self, _t: usize, x: &[f64], xi: Option<&[f64]>, u: &mut [f64]) {
        GlobalPolicy::act(self, x, xi, u);
    }
}
