//! Loading the GPS reference cases (`../shared/reference/gps-cases/*.npz`) in tests.
//!
//! The directory is `$SMTGPS_REFERENCE_DIR` if set, else `../shared/reference/gps-cases` beside
//! the workspace root. Where it is absent (a user's own clone), [`Case::load`] prints a notice and
//! returns `None`, and the test returns early; CI has the files, so there the tests always run.
#![allow(dead_code)]

pub mod splitmix;

use std::collections::HashMap;
use std::path::PathBuf;

use smtgps_shared::cost::expansion::CostExpansion;
use smtgps_shared::local::controller::LinearGaussianController;
use smtgps_shared::model::dynamics::{
    FitOptions, GmmOptions, LinearGaussianDynamics, PriorOptions, StopRule,
};
use smtgps_shared::shape::Shape;

/// Where the reference cases live.
pub fn reference_dir() -> PathBuf {
    if let Ok(dir) = std::env::var("SMTGPS_REFERENCE_DIR") {
        return PathBuf::from(dir);
    }
    // CARGO_MANIFEST_DIR is <workspace>/shared; the team's material sits beside the workspace.
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/reference/gps-cases")
}

/// One reference case: every array of an `.npz`, as f64 (int arrays converted), with its shape.
pub struct Case {
    pub name: String,
    arrays: HashMap<String, (Vec<usize>, Vec<f64>)>,
}

impl Case {
    /// Loads `<reference_dir>/<name>.npz`, or prints a notice and returns None if it is absent.
    pub fn load(name: &str) -> Option<Case> {
        let path = reference_dir().join(format!("{name}.npz"));
        if !path.exists() {
            eprintln!(
                "NOTICE: reference case {} not found; skipping (set SMTGPS_REFERENCE_DIR)",
                path.display()
            );
            return None;
        }
        let mut archive = npyz::npz::NpzArchive::open(&path)
            .unwrap_or_else(|e| panic!("cannot open {}: {e}", path.display()));
        let names: Vec<String> = archive.array_names().map(|s| s.to_string()).collect();
        let mut arrays = HashMap::new();
        for n in names {
            let npy = archive
                .by_name(&n)
                .unwrap_or_else(|e| panic!("{n}: {e}"))
                .unwrap_or_else(|| panic!("{n} missing"));
            let shape: Vec<usize> = npy.shape().iter().map(|&s| s as usize).collect();
            let data: Vec<f64> = match npy.dtype() {
                npyz::DType::Plain(ts) if ts.type_char() == npyz::TypeChar::Float => {
                    npy.into_vec::<f64>().unwrap_or_else(|e| panic!("{n}: {e}"))
                }
                npyz::DType::Plain(ts) if ts.type_char() == npyz::TypeChar::Bool => npy
                    .into_vec::<bool>()
                    .unwrap_or_else(|e| panic!("{n}: {e}"))
                    .into_iter()
                    .map(|b| if b { 1.0 } else { 0.0 })
                    .collect(),
                _ => npy
                    .into_vec::<i64>()
                    .unwrap_or_else(|e| panic!("{n}: {e}"))
                    .into_iter()
                    .map(|v| v as f64)
                    .collect(),
            };
            arrays.insert(n, (shape, data));
        }
        Some(Case {
            name: name.to_string(),
            arrays,
        })
    }

    /// The flat row-major data of array `name`.
    pub fn array(&self, name: &str) -> &[f64] {
        &self
            .arrays
            .get(name)
            .unwrap_or_else(|| panic!("{}: no array {name}", self.name))
            .1
    }

    /// The shape of array `name`.
    pub fn shape(&self, name: &str) -> &[usize] {
        &self
            .arrays
            .get(name)
            .unwrap_or_else(|| panic!("{}: no array {name}", self.name))
            .0
    }

    /// A scalar (0-d or 1-element array).
    pub fn scalar(&self, name: &str) -> f64 {
        let a = self.array(name);
        assert_eq!(a.len(), 1, "{}: {name} is not a scalar", self.name);
        a[0]
    }

    /// Whether the case has array `name`.
    pub fn has(&self, name: &str) -> bool {
        self.arrays.contains_key(name)
    }

    /// (T, dX, dU) of the case.
    pub fn dims(&self) -> Shape {
        Shape::new(
            self.scalar("T") as usize,
            self.scalar("dX") as usize,
            self.scalar("dU") as usize,
        )
    }

    /// The LQR cases' dynamics (`Fm`, `fv`, `dynsig`, `x0mu`, `x0sigma`).
    pub fn dynamics(&self) -> LinearGaussianDynamics {
        LinearGaussianDynamics {
            shape: self.dims(),
            fm: self.array("Fm").to_vec(),
            fv: self.array("fv").to_vec(),
            dynsig: self.array("dynsig").to_vec(),
            x0mu: self.array("x0mu").to_vec(),
            x0sigma: self.array("x0sigma").to_vec(),
        }
    }

    /// The LQR cases' cost expansion (`Cm`, `cv`, `cc`).
    pub fn cost(&self) -> CostExpansion {
        CostExpansion {
            shape: self.dims(),
            cm: self.array("Cm").to_vec(),
            cv: self.array("cv").to_vec(),
            cc: self.array("cc").to_vec(),
        }
    }

    /// A controller of the LQR cases: `{prefix}K`, `{prefix}k`, `{prefix}pol_covar`,
    /// `{prefix}chol_pol_covar`, `{prefix}inv_pol_covar` (`prev_` for the previous one, `` for
    /// the dual search's final one).
    pub fn controller(&self, prefix: &str) -> LinearGaussianController {
        let part = |name: &str| self.array(&format!("{prefix}{name}")).to_vec();
        LinearGaussianController {
            shape: self.dims(),
            gain: part("K"),
            bias: part("k"),
            covar: part("pol_covar"),
            chol_covar: part("chol_pol_covar"),
            inv_covar: part("inv_pol_covar"),
        }
    }

    /// The dynamics cases' prior options, with the reference's EM stopping rule.
    pub fn prior_options(&self) -> PriorOptions {
        PriorOptions {
            max_clusters: self.scalar("max_clusters") as usize,
            min_samples_per_cluster: self.scalar("min_samples_per_cluster") as usize,
            max_samples: self.scalar("max_samples") as usize,
            strength: self.scalar("strength"),
            gmm: GmmOptions {
                stop_rule: StopRule::Reference,
                ..GmmOptions::default()
            },
        }
    }

    /// The dynamics cases' fit options: the reference's, with the case's regularisation and
    /// initial-state variance.
    pub fn fit_options(&self) -> FitOptions {
        FitOptions {
            regularization: self.scalar("regularization"),
            initial_state_var: self.scalar("initial_state_var"),
            ..FitOptions::reference()
        }
    }

    /// The dynamics cases' cluster labels (`gmm_cidx`).
    pub fn labels(&self) -> Vec<usize> {
        self.array("gmm_cidx").iter().map(|&v| v as usize).collect()
    }

    /// Every array name, sorted.
    pub fn names(&self) -> Vec<&str> {
        let mut v: Vec<&str> = self.arrays.keys().map(|s| s.as_str()).collect();
        v.sort();
        v
    }
}

/// Largest |a - b| / max(|b|, floor) over two equal-length slices.
pub fn max_rel_err(a: &[f64], b: &[f64], floor: f64) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / y.abs().max(floor))
        .fold(0.0, f64::max)
}
