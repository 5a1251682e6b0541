//! A saved policy's noiseless rollout on one task of a config, printed every 5 steps:
//! `policy_rollout CONFIG FILE.bin CONDITION`.
use smtgps_shared::config::Config;
use smtgps_shared::local::trajectory::rollout_actor;
use smtgps_shared::method::experiment::{make_cost, make_env};
use smtgps_shared::policy::PolicyLearner;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let config = Config::load(&args[0]).expect("config");
    let l = PolicyLearner::load(std::path::Path::new(&args[1]), None).expect("a policy file");
    let c: usize = args[2].parse().expect("condition");
    let cond = config.conditions()[c].clone();
    let mut env = make_env(&config).expect("env");
    let cost = make_cost(&config, &cond);
    let mut p = l.policy();
    let tr = rollout_actor(env.as_mut(), &cond, &mut p, None, cost.as_ref()).expect("rollout");
    for t in (0..tr.shape.t).step_by(5) {
        println!(
            "t {t}: x {:.3} {:.3} u {:.3}",
            tr.xs[2 * t],
            tr.xs[2 * t + 1],
            tr.us[t]
        );
    }
}
