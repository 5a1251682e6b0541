//! Prints a saved policy's mean action over a grid of pendulum states (θ, θ̇): a look at what
//! the network learned near upright. `probe_policy FILE.bin`.
use smtgps_shared::policy::PolicyLearner;
fn main() {
    let path = std::env::args().nth(1).expect("a learner-after-taskN.bin");
    let l = PolicyLearner::load(std::path::Path::new(&path), None).expect("a policy file");
    let mut p = l.policy();
    let mut u = [0.0];
    for v in [-1.0, 0.0, 1.0] {
        let row: Vec<String> = [-0.3, -0.1, -0.05, 0.0, 0.05, 0.1, 0.3]
            .iter()
            .map(|th| {
                p.mean_action(&[*th, v], &mut u);
                format!("{:+.2}", u[0])
            })
            .collect();
        println!("θ̇ {v:+.1}: θ -0.3..0.3 → {}", row.join(" "));
    }
}
