//! Prints, for each learner state file given, Gradient Projection Memory's basis size per layer
//! (`[policy] gpm_threshold`; empty without a memory): how much of each layer the earlier tasks
//! have fixed.
//!
//! ```text
//! cargo run --release -p smtgps-shared --example gpm_ranks -- runs/peg/learner-after-task*.bin
//! ```

use std::path::Path;
use std::process::ExitCode;

use smtgps_shared::policy::PolicyLearner;

fn main() -> ExitCode {
    let mut code = ExitCode::SUCCESS;
    for p in std::env::args().skip(1) {
        match PolicyLearner::load(Path::new(&p), None) {
            Ok(l) => {
                let dims: Vec<usize> = l.layout().sizes()[..l.layout().n_layers()]
                    .iter()
                    .map(|n| n + 1)
                    .collect();
                println!("{p}: bases {:?} of {dims:?}", l.memory_ranks());
            }
            Err(e) => {
                eprintln!("gpm_ranks: {p}: {e}");
                code = ExitCode::FAILURE;
            }
        }
    }
    code
}
