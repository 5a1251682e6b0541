//! Which [`Method`] a config names: the one place that maps `[policy] mode` to a method.

use crate::config::Config;
use crate::method::interface::Method;
use crate::method::mdgps::method::Mdgps;
use crate::method::policy1::Policy1;
use crate::method::request::Serving;
use crate::method::smtgps::SmtGps;
use crate::policy::Mode;

/// The method `config`'s `[policy] mode` names, after `first` units of progress (`first` > 0:
/// a resumed run; tasks done for a sequential method, iterations done for an all-at-once one);
/// `untrained`: the policy has not been trained yet.
pub fn for_config(config: &Config, first: usize, untrained: bool) -> Box<dyn Method> {
    let ilqr = config.ilqr();
    let tasks = config.run().task_order.len();
    let smtgps = || SmtGps::new(ilqr, config.search().retry_after, tasks, first);
    match config.policy().mode {
        Mode::Smtgps => Box::new(smtgps()),
        Mode::Policy1 => Box::new(Policy1(smtgps())),
        Mode::Mdgps if first > 0 => Box::new(Mdgps::resumed(
            tasks,
            config.mdgps_options().iterations,
            first,
        )),
        Mode::Mdgps => Box::new(Mdgps::new(
            tasks,
            config.mdgps_options().iterations,
            untrained,
        )),
    }
}

/// What the workers serving `config`'s method do differently.
pub fn serving(config: &Config) -> Serving {
    for_config(config, 0, true).serving()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::method::request::Request;
    use std::path::Path;

    fn config(mode: &str) -> Config {
        let text = include_str!("../../../configs/pendulum.toml").replacen(
            "[policy]\n",
            &format!("[policy]\nmode = \"{mode}\"\n"),
            1,
        );
        Config::parse(&text, Path::new("configs/pendulum.toml")).expect("shipped config")
    }

    #[test]
    fn each_mode_names_its_method_and_the_learner_agrees_on_anchors() {
        for (mode, name) in [
            ("smtgps", "smt-gps"),
            ("policy1", "policy1"),
            ("mdgps", "mdgps"),
        ] {
            let c = config(mode);
            assert_eq!(c.policy().mode.name(), mode);
            let m = for_config(&c, 0, true);
            assert_eq!(m.name(), name);
            assert_eq!(m.serving(), serving(&c));
            // The learner's λ rule and the method's serving say the same thing.
            assert_eq!(
                m.serving().anchors,
                c.policy().mode.keeps_anchors(),
                "{mode}"
            );
            assert_eq!(m.units(), c.run().task_order.len());
            assert_eq!(m.next(), Request::Begin { unit: 0 });
        }
    }
}
