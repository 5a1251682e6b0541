//! The shipped configs name only what differs from the built-in defaults: each one still loads
//! to the same experiment as the full file it replaced (every key written out, kept in
//! `tests/fixtures/`), its resolved text loads to it again, and a misspelt key is named with the
//! nearest valid one.

use std::path::{Path, PathBuf};

use smtgps_shared::config::{Config, Override};

fn repo(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(path)
}

/// `[mdgps] iterations` left out means `[ilqr] max_iterations`: the full files wrote it out.
fn normalised(mut c: Config) -> Config {
    let iterations = Some(c.mdgps_options().iterations);
    match &mut c {
        Config::Pendulum(c) => c.mdgps.iterations = iterations,
        Config::Peg(c) => c.mdgps.iterations = iterations,
    }
    c
}

#[test]
fn each_shipped_config_loads_to_the_full_file_it_replaced() {
    for name in ["pendulum", "peg", "pendulum-model"] {
        let shipped = Config::load(repo(&format!("configs/{name}.toml"))).unwrap();
        let full = Config::load(repo(&format!("shared/tests/fixtures/{name}-full.toml"))).unwrap();
        assert_eq!(normalised(shipped), normalised(full), "configs/{name}.toml");
    }
}

#[test]
fn the_shipped_configs_name_at_most_30_keys() {
    for name in ["pendulum", "peg", "pendulum-model"] {
        let text = std::fs::read_to_string(repo(&format!("configs/{name}.toml"))).unwrap();
        let table: toml::Table = toml::from_str(&text).unwrap();
        let keys: usize = table
            .values()
            .map(|v| v.as_table().map_or(1, |t| t.len()))
            .sum();
        assert!(keys <= 30, "configs/{name}.toml names {keys} keys");
    }
}

#[test]
fn the_resolved_text_names_every_key_and_loads_to_the_same_config() {
    for name in ["pendulum", "peg", "pendulum-model"] {
        let path = repo(&format!("configs/{name}.toml"));
        let sets = [
            Override::parse("policy.ewc_lambda=10").unwrap(),
            Override::parse("pipeline.samplers=3").unwrap(),
        ];
        let (config, text) = Config::load_resolved(&path, &sets).unwrap();
        assert_eq!(config.policy().ewc_lambda, 10.0);
        assert_eq!(config.pipeline().samplers, 3);
        let back = Config::parse(&text, Path::new("resolved.toml")).unwrap();
        assert_eq!(
            back, config,
            "{name}: the resolved text loads to another config"
        );
        // Every key is there with its origin; what the file and --set give is marked so.
        let table: toml::Table = toml::from_str(&text).unwrap();
        let full = toml::from_str::<toml::Table>(&config.to_toml()).unwrap();
        assert_eq!(table, full);
        assert!(text.contains("ewc_lambda = 10.0  # --set"), "{text}");
        assert!(text.contains("samplers = 3  # --set"), "{text}");
        assert!(text.contains("threads = 2  # file"), "{text}");
        assert!(text.contains("heartbeat_ms = 100  # default"), "{text}");
    }
}

#[test]
fn a_file_of_its_environment_alone_takes_every_default() {
    let c = Config::parse("environment = \"pendulum\"\n", Path::new("min.toml")).unwrap();
    let Config::Pendulum(p) = &c else {
        panic!("not a pendulum config")
    };
    assert_eq!(p.env, smtgps_sim::pendulum::PendulumParams::default());
    assert_eq!(p.policy, smtgps_shared::policy::PolicyConfig::default());
    // The task order left out is every condition in order.
    assert_eq!(p.run.task_order, vec![0, 1, 2, 3]);
    assert_eq!(p.run.name, "default");
}

#[test]
fn a_misspelt_key_or_section_is_named_with_the_nearest_valid_one() {
    for (text, said) in [
        (
            "environment = \"pendulum\"\n[policy]\newc_lambd = 1.0\n",
            "did you mean `policy.ewc_lambda`?",
        ),
        (
            "environment = \"peg\"\n[polcy]\nlr = 1.0\n",
            "did you mean `policy`?",
        ),
        (
            "environment = \"pendulum\"\n[pipeline]\nsampler = 3\n",
            "did you mean `pipeline.samplers`?",
        ),
    ] {
        let e = Config::parse(text, Path::new("x.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("x.toml: ") && e.contains(said), "{e}");
    }
    // Through --set too: the key is checked the same way.
    let e = Config::parse_with(
        "environment = \"pendulum\"\n",
        Path::new("x.toml"),
        &[Override::parse("ilqr.sample=3").unwrap()],
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("did you mean `ilqr.samples`?"), "{e}");
}
