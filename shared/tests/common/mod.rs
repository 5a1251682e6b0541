//! Loading the GPS reference cases (`../shared/reference/gps-cases/*.npz`) in tests.
//!
//! The directory is `$SMTGPS_REFERENCE_DIR` if set, else `../shared/reference/gps-cases` beside
//! the workspace root. Where it is absent (a user's own clone), [`Case::load`] prints a notice and
//! returns `None`, and the test returns early; CI has the files, so there the tests always run.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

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
