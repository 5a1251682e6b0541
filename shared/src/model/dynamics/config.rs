//! `[dynamics]`: the settings of the linear-Gaussian fit and its GMM prior.

use serde::{Deserialize, Serialize};

use super::{FitOptions, GmmPrior, PriorOptions};
use smtgps_sim::params::{ParamError, non_negative, positive};

/// `[dynamics]`: the GMM prior and the fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DynamicsConfig {
    /// Upper bound on the GMM's clusters.
    pub max_clusters: usize,
    /// Transition points per cluster when choosing the cluster count.
    pub min_samples_per_cluster: usize,
    /// The prior keeps the last max_samples − 1 trajectories of the condition.
    pub max_samples: usize,
    /// Multiplier of the prior's weight.
    pub strength: f64,
    /// Ridge added to the xu block of the joint covariance before conditioning.
    pub regularization: f64,
}

impl Default for DynamicsConfig {
    fn default() -> Self {
        let p = PriorOptions::default();
        Self {
            max_clusters: p.max_clusters,
            min_samples_per_cluster: p.min_samples_per_cluster,
            max_samples: p.max_samples,
            strength: p.strength,
            regularization: FitOptions::default().regularization,
        }
    }
}

impl DynamicsConfig {
    /// Checks every value's range; the error names the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        if self.max_clusters < 1 {
            return Err(ParamError::new("max_clusters", 0, "must be >= 1"));
        }
        if self.min_samples_per_cluster < 1 {
            return Err(ParamError::new(
                "min_samples_per_cluster",
                0,
                "must be >= 1",
            ));
        }
        if self.max_samples < 2 {
            return Err(ParamError::new(
                "max_samples",
                self.max_samples,
                "must be >= 2",
            ));
        }
        positive("strength", self.strength)?;
        non_negative("regularization", self.regularization)
    }

    /// A new task's empty GMM prior, seeded from (run seed, task): `run_seed ^ (task << 32)`.
    pub fn prior_for_task(&self, run_seed: u64, task: u64) -> GmmPrior {
        GmmPrior::new(self.prior_options(), run_seed ^ (task << 32))
    }

    /// The prior's options.
    pub fn prior_options(&self) -> PriorOptions {
        PriorOptions {
            max_clusters: self.max_clusters,
            min_samples_per_cluster: self.min_samples_per_cluster,
            max_samples: self.max_samples,
            strength: self.strength,
            ..PriorOptions::default()
        }
    }

    /// The fit's options.
    pub fn fit_options(&self) -> FitOptions {
        FitOptions {
            regularization: self.regularization,
            ..FitOptions::default()
        }
    }
}
