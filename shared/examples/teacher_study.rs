//! The learned-model teacher alone on every task of a config, seeds given on the command line:
//! environment steps to the teacher, whether it is verified, its gymnasium cost.
//! `cargo run --release -p smtgps-shared --example teacher_study -- CONFIG SEED...`
use smtgps_shared::config::Config;
use smtgps_shared::local::rollout::TaskEnv;
use smtgps_shared::local::teacher::learn::learn_teacher;
use smtgps_shared::local::trajectory::rollout;
use smtgps_shared::method::experiment::{make_env, make_search_cost};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let config = Config::load(&args[0]).expect("config");
    let seeds: Vec<u64> = args[1..].iter().map(|s| s.parse().expect("seed")).collect();
    let mut env = make_env(&config).expect("env");
    println!("seed task verified steps rounds gym_cost final_error wall_s");
    for &seed in &seeds {
        for (m, &c) in config.run().task_order.iter().enumerate() {
            let cond = config.conditions()[c].clone();
            let cost = make_search_cost(&config, &cond);
            let t0 = std::time::Instant::now();
            let t = learn_teacher(
                &mut TaskEnv {
                    env: env.as_mut(),
                    condition: &cond,
                    cost: cost.as_ref(),
                },
                config.ilqr(),
                &config.action_limits(),
                config.model(),
                config.search().variance,
                (seed, m as u64, 0),
            )
            .expect("teacher");
            let tr =
                rollout(env.as_mut(), &cond, &t.controller, None, cost.as_ref()).expect("rollout");
            let gym = env.benchmark_cost(&tr.xs, &tr.us).unwrap_or(f64::NAN);
            if std::env::var_os("VERBOSE").is_some() {
                let kmax = t.controller.gain.iter().fold(0.0f64, |a, k| a.max(k.abs()));
                let umax = tr.us.iter().fold(0.0f64, |a, u| a.max(u.abs()));
                for r in &t.rounds {
                    eprintln!("  round: {r:?}");
                }
                let over = tr.us.iter().filter(|u| u.abs() > 2.0).count();
                eprintln!("  max|K| {kmax:.1}, max|u| {umax:.2}, commands over the limit {over}");
                let g = &t.controller.gain;
                for s in (0..100).step_by(5) {
                    eprintln!(
                        "   t {s}: x {:.3} {:.3} u {:.3} K {:.2} {:.2}",
                        tr.xs[2 * s],
                        tr.xs[2 * s + 1],
                        tr.us[s],
                        g[2 * s],
                        g[2 * s + 1]
                    );
                }
            }
            let dx = tr.shape.dx;
            let last = &tr.xs[tr.xs.len() - dx..];
            let error = env.goal_error(last);
            println!(
                "{seed} {} {} {} {} {gym:.1} {error:.4} {:.2}",
                m + 1,
                t.verified,
                t.steps,
                t.rounds.len(),
                t0.elapsed().as_secs_f64()
            );
        }
    }
}
