//! The learner's state file: everything needed to continue training or to run the policy.
//!
//! # Format (version 8; version 7, without gpm_threshold, is read with 0; version 6, without consolidation and online_gamma, is read as
//! `separate` and 1; version 5, also without importance, as `fisher`; version 4, also without
//! lwf_lambda and relabel_radius, with both 0)
//! All integers and floats little-endian. A "vec" is a u64 length followed by that many f64.
//!
//! | field            | encoding                                                        |
//! |------------------|-----------------------------------------------------------------|
//! | magic            | the 8 bytes `SMTGPSPL`                                          |
//! | version          | u32 = 8                                                         |
//! | layer sizes      | u64 count, then count × u64                                     |
//! | mode             | u8: 0 SMT-GPS, 1 Policy1, 2 MDGPS                               |
//! | seed             | u64                                                             |
//! | features         | u8: 0 state, 1 angle-trig; then u64 dX of the state             |
//! | input scales     | vec input_scale, vec input_offset                               |
//! | training extras  | f64 fisher_floor, lr_final_fraction; u8 activation (0 ReLU, 1 leaky ReLU, 2 softplus, 3 tanh); u64 relabel_rounds, relabel_rollouts; f64 relabel_noise; u64 relabel_steps; u8 relabel_time (0 clock, 1 nearest); f64 lwf_lambda, relabel_radius (version 5); u8 importance (0 fisher, 1 mas; version 6; 2 si, version 7); u8 consolidation (0 separate, 1 online), f64 online_gamma, si_damping (version 7); f64 gpm_threshold, u64 gpm_from_layer (version 8) |
//! | hyperparameters  | f64 init_std, weight_decay, lr, beta1, beta2, eps, ewc_lambda; u64 batch_size, steps_per_task; vec task_lambdas |
//! | normalisation    | u8 0 (none yet) or 1 followed by vec scale, vec bias            |
//! | θ                | vec                                                             |
//! | policy variance  | vec (dU)                                                        |
//! | Adam             | u64 step, vec m, vec v                                          |
//! | anchors          | u64 count, then per anchor: f64 λ_i, f64 floor, vec θ_i, vec F_i |
//!
//! Under importance `si` (byte 2, version 7) the anchors are followed by Synaptic
//! Intelligence's path since the last anchor: vec ω, vec θ^start. With gpm_threshold > 0
//! (version 8) Gradient Projection Memory's bases follow: u64 layer count, then per layer u64
//! dim (n_in + 1) and vec of its columns one after another. Nothing else may follow.
//! Every length is checked against the layer sizes.

use std::path::Path;

use crate::codec::{CodecError, Reader, Writer};
use crate::model::features::Features;
use crate::policy::adam::Adam;
use crate::policy::error::PolicyError;
use crate::policy::ewc::{Consolidation, EwcAnchor, Importance};
use crate::policy::gpm::{LayerBasis, ProjectionMemory};
use crate::policy::learner::{Mode, PolicyConfig, PolicyLearner};
use crate::policy::mlp::{Activation, MlpLayout};
use crate::policy::normalize::Normalization;
use crate::policy::relabel::RelabelTime;
use crate::policy::si::PathIntegral;

/// The first 8 bytes of a policy state file.
pub const MAGIC: &[u8; 8] = b"SMTGPSPL";
/// The format version this build writes and reads.
pub const FORMAT_VERSION: u32 = 8;
/// The oldest format version this build reads.
pub const OLDEST_VERSION: u32 = 4;

impl PolicyLearner {
    /// The state as bytes (see the module documentation for the format).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut w = Writer::default();
        w.raw(MAGIC);
        w.u32(FORMAT_VERSION);
        let sizes = self.layout.sizes();
        w.u64(sizes.len() as u64);
        for s in sizes {
            w.u64(*s as u64);
        }
        let c = &self.config;
        w.u8(c.mode.code());
        w.u64(c.seed);
        w.u8(c.features.to_byte());
        w.u64(self.d_state as u64);
        w.vec(&c.input_scale);
        w.vec(&c.input_offset);
        w.f64(c.fisher_floor);
        w.f64(c.lr_final_fraction);
        w.u8(c.activation.to_byte());
        w.u64(c.relabel_rounds as u64);
        w.u64(c.relabel_rollouts as u64);
        w.f64(c.relabel_noise);
        w.u64(c.relabel_steps as u64);
        w.u8(c.relabel_time.to_byte());
        w.f64(c.lwf_lambda);
        w.f64(c.relabel_radius);
        w.u8(c.importance.to_byte());
        w.u8(c.consolidation.to_byte());
        w.f64(c.online_gamma);
        w.f64(c.si_damping);
        w.f64(c.gpm_threshold);
        w.u64(c.gpm_from_layer as u64);
        for v in [
            c.init_std,
            c.weight_decay,
            c.lr,
            c.beta1,
            c.beta2,
            c.eps,
            c.ewc_lambda,
        ] {
            w.f64(v);
        }
        w.u64(c.batch_size as u64);
        w.u64(c.steps_per_task as u64);
        w.vec(&c.task_lambdas);
        match &self.normalization {
            None => w.u8(0),
            Some(n) => {
                w.u8(1);
                w.vec(&n.scale);
                w.vec(&n.bias);
            }
        }
        w.vec(&self.theta);
        w.vec(&self.policy_variance);
        w.u64(self.adam.step);
        w.vec(&self.adam.m);
        w.vec(&self.adam.v);
        w.u64(self.anchors.len() as u64);
        for a in &self.anchors {
            w.f64(a.lambda);
            w.f64(a.floor);
            w.vec(&a.theta);
            w.vec(&a.fisher);
        }
        if let Some(path) = &self.path {
            w.vec(&path.omega);
            w.vec(&path.start);
        }
        if let Some(memory) = &self.memory {
            w.u64(memory.layers.len() as u64);
            for b in &memory.layers {
                w.u64(b.dim as u64);
                w.vec(&b.columns);
            }
        }
        w.into_bytes()
    }

    /// Writes the state to `path` durably (`crate::durable`: a temporary file beside it,
    /// fsync, rename), so a reader never sees half a file, even after a power cut.
    pub fn save(&self, path: &Path) -> Result<(), PolicyError> {
        crate::durable::write_durably(path, &self.to_bytes()).map_err(|source| PolicyError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Reads a state file written by [`Self::save`]; `expected_sizes` (if given) are the layer
    /// sizes the caller needs, and a file with others is refused with
    /// [`PolicyError::ShapeMismatch`].
    pub fn load(path: &Path, expected_sizes: Option<&[usize]>) -> Result<Self, PolicyError> {
        let bytes = std::fs::read(path).map_err(|source| PolicyError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(&bytes, expected_sizes)
    }

    /// [`Self::load`] for a run whose network has the layer `sizes` and whose `[policy]` is
    /// `config` (a checkpoint it resumes from): [`PolicyError::OtherSettings`] unless the file
    /// holds those settings.
    pub fn load_for(
        path: &Path,
        sizes: &[usize],
        config: &PolicyConfig,
    ) -> Result<Self, PolicyError> {
        let learner = Self::load(path, Some(sizes))?;
        if learner.config() != config {
            return Err(PolicyError::OtherSettings);
        }
        Ok(learner)
    }

    /// Parses the bytes of [`Self::to_bytes`]; see [`Self::load`].
    pub fn from_bytes(bytes: &[u8], expected_sizes: Option<&[usize]>) -> Result<Self, PolicyError> {
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            if bytes.len() < MAGIC.len() && MAGIC.starts_with(bytes) {
                return Err(PolicyError::Truncated {
                    field: "magic",
                    offset: 0,
                    needed: MAGIC.len(),
                    available: bytes.len(),
                });
            }
            return Err(PolicyError::BadMagic {
                found: bytes[..bytes.len().min(MAGIC.len())].to_vec(),
                expected: MAGIC,
            });
        }
        let mut r = Reader::new(bytes, MAGIC.len(), "the network");
        let version = u32::from_le_bytes(r.array::<4>("version")?);
        if !(OLDEST_VERSION..=FORMAT_VERSION).contains(&version) {
            return Err(PolicyError::UnsupportedVersion {
                found: version,
                supported: FORMAT_VERSION,
            });
        }
        let sizes = read_sizes(&mut r, expected_sizes)?;
        let layout = MlpLayout::new(&sizes)
            .map_err(|e| corrupt("layer sizes", &format!("{sizes:?}: {e}")))?;
        let (n_params, d_in, du) = (layout.n_params(), layout.n_inputs(), layout.n_outputs());
        let (config, d_state) = read_config(&mut r, &sizes, d_in, version)?;
        let normalization = match r.u8("normalization flag")? {
            0 => None,
            1 => Some(Normalization {
                scale: r.vec("normalization scale", Some(d_in))?,
                bias: r.vec("normalization bias", Some(d_in))?,
            }),
            f => return Err(corrupt("normalization flag", &format!("byte {f}"))),
        };
        let theta = r.vec("theta", Some(n_params))?;
        let policy_variance = r.vec("policy variance", Some(du))?;
        let step = r.u64("adam step")?;
        let m = r.vec("adam m", Some(n_params))?;
        let v = r.vec("adam v", Some(n_params))?;
        let anchors = read_anchors(&mut r, n_params)?;
        let path = if config.importance == Importance::Si {
            let path = PathIntegral {
                omega: r.vec("si path integral", Some(n_params))?,
                start: r.vec("si path start", Some(n_params))?,
            };
            for (what, v) in [
                ("si path integral", &path.omega),
                ("si path start", &path.start),
            ] {
                if v.iter().any(|x| !x.is_finite()) {
                    return Err(corrupt(what, "holds a non-finite value"));
                }
            }
            Some(path)
        } else {
            None
        };
        let memory = if config.gpm_threshold > 0.0 {
            Some(read_memory(&mut r, &layout)?)
        } else {
            None
        };
        r.finish()?;
        check_values(
            &theta,
            &m,
            &v,
            normalization.as_ref(),
            &policy_variance,
            &anchors,
        )?;
        let adam = Adam {
            params: config.adam(),
            m,
            v,
            step,
        };
        let layout = MlpLayout::with_activation(layout.sizes(), config.activation)
            .map_err(|e| corrupt("layer sizes", &e.to_string()))?;
        Ok(Self {
            config,
            layout,
            theta,
            normalization,
            anchors,
            adam,
            policy_variance,
            d_state,
            path,
            memory,
        })
    }
}

/// Gradient Projection Memory's bases, checked against the layout.
fn read_memory(r: &mut Reader<'_>, layout: &MlpLayout) -> Result<ProjectionMemory, PolicyError> {
    let count = r.usize("projection memory layers")?;
    if count != layout.n_layers() {
        return Err(corrupt(
            "projection memory layers",
            &format!("{count}, the network has {}", layout.n_layers()),
        ));
    }
    let mut layers = Vec::with_capacity(count);
    for _ in 0..count {
        let dim = r.usize("projection memory dimension")?;
        let columns = r.vec("projection memory basis", None)?;
        if columns.iter().any(|x| !x.is_finite()) {
            return Err(corrupt(
                "projection memory basis",
                "holds a non-finite value",
            ));
        }
        layers.push(LayerBasis { dim, columns });
    }
    ProjectionMemory::from_layers(layout, layers)
        .map_err(|e| corrupt("projection memory basis", &e.to_string()))
}

/// The layer sizes, checked against `expected` if given.
fn read_sizes(
    r: &mut Reader<'_>,
    expected_sizes: Option<&[usize]>,
) -> Result<Vec<usize>, PolicyError> {
    let count = r.len("layer sizes", 8)?;
    let mut sizes = Vec::with_capacity(count);
    for _ in 0..count {
        let s = r.u64("layer sizes")?;
        sizes.push(usize::try_from(s).map_err(|_| corrupt("layer sizes", "size overflows"))?);
    }
    if let Some(expected) = expected_sizes
        && expected != sizes.as_slice()
    {
        return Err(PolicyError::ShapeMismatch {
            expected: expected.to_vec(),
            found: sizes,
        });
    }
    Ok(sizes)
}

/// The learner's settings and the state dimension, checked (the network takes `d_in` inputs).
fn read_config(
    r: &mut Reader<'_>,
    sizes: &[usize],
    d_in: usize,
    version: u32,
) -> Result<(PolicyConfig, usize), PolicyError> {
    let byte = r.u8("mode")?;
    let mode = Mode::from_code(byte)
        .ok_or_else(|| corrupt("mode", &format!("unknown mode byte {byte}")))?;
    let seed = r.u64("seed")?;
    let features = Features::from_byte(r.u8("features")?)
        .ok_or_else(|| corrupt("features", "unknown features byte"))?;
    let d_state = r.usize("state dimension")?;
    let input_scale = r.vec("input_scale", None)?;
    let input_offset = r.vec("input_offset", None)?;
    let fisher_floor = r.f64("fisher_floor")?;
    let lr_final_fraction = r.f64("lr_final_fraction")?;
    let activation = Activation::from_byte(r.u8("activation")?)
        .ok_or_else(|| corrupt("activation", "unknown activation byte"))?;
    let relabel_rounds = r.usize("relabel_rounds")?;
    let relabel_rollouts = r.usize("relabel_rollouts")?;
    let relabel_noise = r.f64("relabel_noise")?;
    let relabel_steps = r.usize("relabel_steps")?;
    let relabel_time = RelabelTime::from_byte(r.u8("relabel_time")?)
        .ok_or_else(|| corrupt("relabel_time", "unknown relabel-time byte"))?;
    let (lwf_lambda, relabel_radius) = if version >= 5 {
        (r.f64("lwf_lambda")?, r.f64("relabel_radius")?)
    } else {
        (0.0, 0.0)
    };
    let importance = if version >= 6 {
        Importance::from_byte(r.u8("importance")?)
            .ok_or_else(|| corrupt("importance", "unknown importance byte"))?
    } else {
        Importance::Fisher
    };
    let gpm_threshold_at = version >= 8;
    let (consolidation, online_gamma, si_damping) = if version >= 7 {
        let byte = r.u8("consolidation")?;
        let consolidation = Consolidation::from_byte(byte)
            .ok_or_else(|| corrupt("consolidation", "unknown consolidation byte"))?;
        (consolidation, r.f64("online_gamma")?, r.f64("si_damping")?)
    } else {
        (
            Consolidation::Separate,
            1.0,
            PolicyConfig::default().si_damping,
        )
    };
    let (gpm_threshold, gpm_from_layer) = if gpm_threshold_at {
        (r.f64("gpm_threshold")?, r.usize("gpm_from_layer")?)
    } else {
        (0.0, PolicyConfig::default().gpm_from_layer)
    };
    if features.dim(d_state) != d_in {
        return Err(corrupt(
            "state dimension",
            &format!(
                "{d_state} gives {} features, the network takes {d_in}",
                features.dim(d_state)
            ),
        ));
    }
    let mut h = [0.0; 7];
    for v in &mut h {
        *v = r.f64("hyperparameters")?;
    }
    let batch_size = r.usize("batch_size")?;
    let steps_per_task = r.usize("steps_per_task")?;
    let task_lambdas = r.vec("task_lambdas", None)?;
    let config = PolicyConfig {
        hidden: sizes[1..sizes.len() - 1].to_vec(),
        init_std: h[0],
        weight_decay: h[1],
        lr: h[2],
        beta1: h[3],
        beta2: h[4],
        eps: h[5],
        mode,
        ewc_lambda: h[6],
        task_lambdas,
        batch_size,
        steps_per_task,
        seed,
        features,
        input_scale,
        input_offset,
        fisher_floor,
        lr_final_fraction,
        activation,
        relabel_rounds,
        relabel_rollouts,
        relabel_noise,
        relabel_steps,
        relabel_time,
        lwf_lambda,
        relabel_radius,
        importance,
        consolidation,
        online_gamma,
        si_damping,
        gpm_threshold,
        gpm_from_layer,
    };
    config
        .validate()
        .map_err(|e| corrupt("hyperparameters", &e.to_string()))?;
    Ok((config, d_state))
}

/// The EWC anchors, each with `n_params` entries.
fn read_anchors(r: &mut Reader<'_>, n_params: usize) -> Result<Vec<EwcAnchor>, PolicyError> {
    // At least λ and two lengths per anchor; the fields then report their own truncation.
    let n_anchors = r.len("anchors", 24)?;
    let mut anchors = Vec::with_capacity(n_anchors);
    for _ in 0..n_anchors {
        let lambda = r.f64("anchor lambda")?;
        let floor = r.f64("anchor floor")?;
        anchors.push(EwcAnchor {
            lambda,
            floor,
            theta: r.vec("anchor theta", Some(n_params))?,
            fisher: r.vec("anchor fisher", Some(n_params))?,
        });
    }
    Ok(anchors)
}

/// Every stored number finite, the variance positive, λ and F non-negative.
fn check_values(
    theta: &[f64],
    m: &[f64],
    v: &[f64],
    normalization: Option<&Normalization>,
    policy_variance: &[f64],
    anchors: &[EwcAnchor],
) -> Result<(), PolicyError> {
    let finite = |field: &'static str, v: &[f64]| match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(corrupt(field, &format!("entry {i} is {}", v[i]))),
    };
    finite("theta", theta)?;
    finite("adam m", m)?;
    finite("adam v", v)?;
    if let Some(n) = normalization {
        finite("normalization scale", &n.scale)?;
        finite("normalization bias", &n.bias)?;
    }
    if policy_variance.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
        return Err(corrupt("policy variance", "entries must be finite and > 0"));
    }
    for a in anchors {
        finite("anchor theta", &a.theta)?;
        finite("anchor fisher", &a.fisher)?;
        if !(a.lambda.is_finite() && a.lambda >= 0.0) || a.fisher.iter().any(|f| *f < 0.0) {
            return Err(corrupt("anchor", "λ and Fisher entries must be ≥ 0"));
        }
    }
    Ok(())
}

fn corrupt(field: &'static str, reason: &str) -> PolicyError {
    PolicyError::Corrupt {
        field,
        reason: reason.to_string(),
    }
}

impl From<CodecError> for PolicyError {
    fn from(e: CodecError) -> Self {
        match e {
            CodecError::Truncated {
                field,
                offset,
                needed,
                available,
            } => PolicyError::Truncated {
                field,
                offset,
                needed,
                available,
            },
            CodecError::Corrupt { field, reason } => PolicyError::Corrupt { field, reason },
        }
    }
}
