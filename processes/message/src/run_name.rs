//! The run name that scopes every service of one job (`smtgps/<run>/<channel>`).

use core::fmt;

use crate::channel::Channel;
use crate::error::MessageError;

/// A validated run name: the scope of every service name (`smtgps/<run>/<channel>`).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct RunName(String);

impl RunName {
    /// The default run.
    pub const DEFAULT: &'static str = "default";

    /// Validates a run name: 1–64 characters of `A-Z a-z 0-9 . _ -`, not `.` or `..`. A `/`
    /// is refused so that two runs can never share a service name.
    pub fn new(name: &str) -> Result<Self, MessageError> {
        smtgps_shared::config::check_run_name(name).map_err(|reason| MessageError::RunName {
            name: name.to_string(),
            reason,
        })?;
        Ok(RunName(name.to_string()))
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// `smtgps/<run>/<channel>`, the name of the channel's publish-subscribe and event services.
    pub fn service_name(&self, channel: Channel) -> String {
        format!("smtgps/{}/{}", self.0, channel.name())
    }
}

impl fmt::Display for RunName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_names_are_validated() {
        assert!(RunName::new("default").is_ok());
        assert!(RunName::new("peg-2024_01.a").is_ok());
        for bad in ["", "a/b", "..", "with space", &"x".repeat(65)] {
            assert!(matches!(
                RunName::new(bad),
                Err(MessageError::RunName { .. })
            ));
        }
        let run = RunName::new("r1").unwrap();
        assert_eq!(
            run.service_name(Channel::Trajectory),
            "smtgps/r1/trajectory"
        );
    }
}
