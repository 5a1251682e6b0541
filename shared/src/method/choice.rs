//! Which [`Method`] a config names: the one place that maps `[policy] mode` to a method.

use crate::config::Config;
use crate::method::interface::Method;
use crate::method::mdgps::method::Mdgps;
use crate::method::policy1::Policy1;
use crate::method::request::Serving;
use crate::method::smtgps::SmtGps;
use crate::policy::Mode;

/// The method `config`'s `[policy] mode` names, at task `first` (`first` > 0: a resumed run);
/// `untrained`: the policy has not been trained yet.
pub fn for_config(config: &Config, first: usize, untrained: bool) -> Box<dyn Method> {
    let ilqr = config.ilqr();
    let tasks = config.run().task_order.len();
    let smtgps = || SmtGps::new(ilqr, config.search().retry_after, tasks, first);
    match config.policy().mode {
        Mode::Smtgps => Box::new(smtgps()),
        Mode::Policy1 => Box::new(Policy1(smtgps())),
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
