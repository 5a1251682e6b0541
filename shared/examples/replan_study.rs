//! The learned-model teacher of one task and its imitation by the policy, with the DAgger
//! labels of the clock (K_t at the visited step) or of a re-plan on a model fitted to the
//! task's transitions (`model::replan`): whether the policy alone holds the task.
//! `LABELS=clock|replan EVERY=10 ITERS=20 cargo run --release -p smtgps-shared --example
//! replan_study -- CONFIG CONDITION SEED...`
use smtgps_shared::config::Config;
use smtgps_shared::experiment::{make_cost, make_env, make_search_cost};
use smtgps_shared::ilqr::{RolloutId, rollout_noise};
use smtgps_shared::local_loop::SampleOutcome;
use smtgps_shared::model::plan::IlqrSettings;
use smtgps_shared::model::replan::{ReplanSettings, replan_labels};
use smtgps_shared::model::rff::{RffModel, RffSpec};
use smtgps_shared::model::teacher::learn_teacher;
use smtgps_shared::policy::{PolicyLearner, TaskData};
use smtgps_shared::shape::Shape;
use smtgps_shared::trajectory::{Trajectory, rollout, rollout_actor};

fn var(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let config = Config::load(&args[0]).expect("config");
    let c: usize = args[1].parse().expect("condition");
    let seeds: Vec<u64> = args[2..].iter().map(|s| s.parse().expect("seed")).collect();
    let replan = std::env::var("LABELS").map_or(true, |v| v == "replan");
    let settings = ReplanSettings {
        every: var("EVERY", 10),
        ilqr: IlqrSettings {
            iterations: var("ITERS", 20),
            tolerance: 1e-4,
            prune_at: 0,
            prune_ratio: 1.3,
        },
        coach: std::env::var("COACH")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(0.0),
    };
    let mut env = make_env(&config).expect("env");
    let d = env.dims();
    let shape = Shape::new(d.horizon, d.dx, d.du);
    let cond = config.conditions()[c].clone();
    let search_cost = make_search_cost(&config, &cond);
    let cost = make_cost(&config, &cond);
    let limits = config.action_limits();
    let m = config.model();
    let spec = RffSpec {
        dx: d.dx,
        du: d.du,
        features: m.observation,
        input_scale: m.input_scale.clone(),
        limits: limits.clone(),
        count: m.features,
        length_scale: m.length_scale,
        ridge: m.ridge,
    };
    let pol = config.policy();
    let samples = config.ilqr().samples + config.pipeline().collect_samples;
    println!("seed labels held final_angle gym_cost label_s");
    for &seed in &seeds {
        let t = learn_teacher(
            env.as_mut(),
            &cond,
            search_cost.as_ref(),
            config.ilqr(),
            &limits,
            m,
            config.search().variance,
            (seed, 0, 0),
        )
        .expect("teacher");
        let guide = rollout(env.as_mut(), &cond, &t.controller, None, cost.as_ref()).unwrap();
        let mut noise = Vec::new();
        let mut dm: Vec<Trajectory> = vec![guide.clone()];
        for j in 1..samples {
            let id = RolloutId {
                run_seed: seed,
                task: 0,
                iteration: 0,
                sample: j as u64,
            };
            rollout_noise(shape, config.ilqr().noise_smoothing, id, &mut noise);
            dm.push(
                rollout(
                    env.as_mut(),
                    &cond,
                    &t.controller,
                    Some(&noise),
                    cost.as_ref(),
                )
                .unwrap(),
            );
        }
        let mut learner = PolicyLearner::new(d.dx, d.du, pol.clone()).unwrap();
        let data = TaskData::from_samples(&dm, &t.controller).unwrap();
        learner.train(&data, pol.steps_per_task).unwrap();
        let mut seen = dm.clone();
        let mut grown = data.clone();
        let mut relabelled: Option<TaskData> = None;
        let mut label_s = 0.0;
        for round in 0..pol.relabel_rounds {
            let mut visited = Vec::new();
            for j in 0..=pol.relabel_rollouts {
                let mut p = learner.policy();
                let xi = (j > 0).then(|| {
                    let id = RolloutId {
                        run_seed: seed,
                        task: 0,
                        iteration: (2 << 40) | round as u64,
                        sample: j as u64,
                    };
                    rollout_noise(shape, 0.0, id, &mut noise);
                    noise.iter_mut().for_each(|v| *v *= pol.relabel_noise);
                    noise.clone()
                });
                visited.push(
                    rollout_actor(env.as_mut(), &cond, &mut p, xi.as_deref(), cost.as_ref())
                        .unwrap(),
                );
            }
            seen.extend(visited.iter().cloned());
            let mut extra = TaskData::from_samples(&visited, &t.controller).unwrap();
            if replan {
                let t0 = std::time::Instant::now();
                let (mut xs, mut us, mut next) = (Vec::new(), Vec::new(), Vec::new());
                for tr in &seen {
                    for s in 0..shape.t - 1 {
                        xs.extend_from_slice(tr.x(s));
                        us.extend_from_slice(tr.u(s));
                        next.extend_from_slice(tr.x(s + 1));
                    }
                }
                let model = RffModel::fit(&spec, &xs, &us, &next, seed ^ round as u64).unwrap();
                let plan_limits: Vec<f64> = limits.iter().map(|l| l * m.plan_limit).collect();
                let mut p = learner.policy();
                for (i, tr) in visited.iter().enumerate() {
                    let mut mean = vec![0.0; shape.t * d.du];
                    for s in 0..shape.t {
                        p.mean_action(tr.x(s), &mut mean[s * d.du..(s + 1) * d.du]);
                    }
                    let labels = replan_labels(
                        &model,
                        search_cost.as_ref(),
                        &tr.xs,
                        &tr.us,
                        &mean,
                        &guide.us,
                        &plan_limits,
                        &limits,
                        &settings,
                    );
                    let n = shape.t * d.du;
                    extra.targets[i * n..(i + 1) * n].copy_from_slice(&labels);
                }
                label_s += t0.elapsed().as_secs_f64();
            }
            extra.clip_targets(&limits).unwrap();
            grown = TaskData::merged(&[&grown, &extra]).unwrap();
            relabelled = Some(match relabelled {
                None => extra,
                Some(r) => TaskData::merged(&[&r, &extra]).unwrap(),
            });
            learner.train(&grown, pol.relabel_steps).unwrap();
        }
        let rms = |d: &TaskData| {
            (2.0 * learner.loss(d, None).unwrap().data * config.search().variance).sqrt()
        };
        let rms_relabelled = relabelled.as_ref().map_or(f64::NAN, rms);
        let mut p = learner.policy();
        let tr = rollout_actor(env.as_mut(), &cond, &mut p, None, cost.as_ref()).unwrap();
        eprintln!(
            "  rms error on D_m {:.3}, on the relabelled points {rms_relabelled:.3}",
            rms(&data)
        );
        let held = SampleOutcome::of(env.as_ref(), config.ilqr(), &tr.xs, &tr.costs).succeeded;
        let gym = env.benchmark_cost(&tr.xs, &tr.us).unwrap_or(f64::NAN);
        let th = tr.final_state()[0];
        let wrapped =
            (th + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
        println!(
            "{seed} {} {held} {wrapped:.4} {gym:.1} {label_s:.1}",
            if replan { "replan" } else { "clock" }
        );
    }
}
