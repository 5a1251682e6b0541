//! `[mdgps]`: the batch baseline's own settings (the rest is the config's `[ilqr]`,
//! `[dynamics]` and `[policy]`).

/// MDGPS's own settings (the rest is the config's `[ilqr]`, `[dynamics]` and `[policy]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MdgpsOptions {
    /// Iterations of the whole loop.
    pub iterations: usize,
    /// Adam steps of each S-step.
    pub policy_steps: usize,
    /// Bounds of the step multiplier (GPS: 0.5 and 3).
    pub min_step_mult: f64,
    pub max_step_mult: f64,
}

/// The config's `[mdgps]` section: Algorithm 1's own settings, for `smtgps mdgps` and for
/// `smtgps run` under `[policy] mode = "mdgps"`. The section may be left out (files written
/// before it existed); each key left out takes the default below.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MdgpsConfig {
    /// Iterations of the whole loop (default: `[ilqr] max_iterations`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub iterations: Option<usize>,
    /// Adam steps of each S-step (2000).
    pub policy_steps: usize,
    /// Bounds of the step multiplier (the GPS reference's 0.5 and 3).
    pub min_step_mult: f64,
    pub max_step_mult: f64,
}

fn default_policy_steps() -> usize {
    2000
}

fn default_min_step_mult() -> f64 {
    0.5
}

fn default_max_step_mult() -> f64 {
    3.0
}

impl Default for MdgpsConfig {
    fn default() -> Self {
        MdgpsConfig {
            iterations: None,
            policy_steps: default_policy_steps(),
            min_step_mult: default_min_step_mult(),
            max_step_mult: default_max_step_mult(),
        }
    }
}

impl MdgpsConfig {
    /// The options, with `max_iterations` where `iterations` is left out.
    pub fn options(&self, max_iterations: usize) -> MdgpsOptions {
        MdgpsOptions {
            iterations: self.iterations.unwrap_or(max_iterations),
            policy_steps: self.policy_steps,
            min_step_mult: self.min_step_mult,
            max_step_mult: self.max_step_mult,
        }
    }

    /// Checks the section; the error names the key.
    pub fn validate(&self) -> Result<(), smtgps_sim::params::ParamError> {
        use smtgps_sim::params::ParamError;
        if self.iterations == Some(0) {
            return Err(ParamError::new("iterations", 0, "must be >= 1"));
        }
        if self.policy_steps == 0 {
            return Err(ParamError::new("policy_steps", 0, "must be >= 1"));
        }
        if !(self.min_step_mult.is_finite() && self.min_step_mult > 0.0) {
            return Err(ParamError::new(
                "min_step_mult",
                self.min_step_mult,
                "must be finite and > 0",
            ));
        }
        if !(self.max_step_mult.is_finite() && self.max_step_mult >= self.min_step_mult) {
            return Err(ParamError::new(
                "max_step_mult",
                self.max_step_mult,
                format!(
                    "must be finite and >= min_step_mult ({})",
                    self.min_step_mult
                ),
            ));
        }
        Ok(())
    }
}
