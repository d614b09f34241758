//! The `[log] level` (and `RUST_LOG`) directives into a tracing filter, without a panic.
//!
//! tracing-subscriber 0.3's directive parser slices its input at byte offsets it counts as
//! characters, so a non-ASCII directive (`if,,-,\u{a0}=,`, found by the config_parse fuzz target)
//! panics inside it instead of returning an error. Directives are targets (module paths) and
//! levels, ASCII in this crate, so anything else is refused here, naming the byte, before the
//! parser sees it.

use tracing_subscriber::EnvFilter;

/// The filter for `directives`, or why it is not one.
pub fn log_filter(directives: &str) -> Result<EnvFilter, String> {
    if let Some((at, c)) = directives.char_indices().find(|(_, c)| !c.is_ascii()) {
        return Err(format!(
            "'{directives}' is not a tracing filter: byte {at} is {c:?}, and directives (targets and levels) are ASCII"
        ));
    }
    EnvFilter::builder()
        .parse(directives)
        .map_err(|e| format!("'{directives}' is not a tracing filter: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_and_targets_parse() {
        assert!(log_filter("info").is_ok());
        assert!(log_filter("aerograsp=debug,mavlink=warn").is_ok());
    }

    /// Before: the fuzz input's level went straight to tracing-subscriber, which panicked
    /// ("byte index 3 is not a char boundary").
    #[test]
    fn a_non_ascii_directive_is_an_error_naming_the_byte() {
        let e = log_filter("if,,,-,-,,\u{a0}\u{a0}\u{4a0}=,").unwrap_err();
        assert!(e.contains("byte 10") && e.contains("ASCII"), "{e}");
        assert!(log_filter("\u{a0}").is_err());
    }

    #[test]
    fn a_bad_ascii_directive_is_an_error() {
        let e = log_filter("aerograsp=loud").unwrap_err();
        assert!(e.contains("is not a tracing filter"), "{e}");
    }
}
