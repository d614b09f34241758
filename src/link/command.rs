//! COMMAND_LONG with ACK wait and retries.

use std::time::Duration;

#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum CommandError {
    #[error("command {command}: no COMMAND_ACK after {attempts} tries (timeout {timeout:?})")]
    Timeout { command: String, attempts: u32, timeout: Duration },
    #[error("command {command}: {result}{}", reason.as_ref().map(|r| format!(": {r}")).unwrap_or_default())]
    Denied { command: String, result: String, reason: Option<String> },
    #[error("command {command}: link is down")]
    LinkDown { command: String },
    #[error("command {command}: send failed: {message}")]
    Send { command: String, message: String },
}
