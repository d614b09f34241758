//! The `[log] level` (and `RUST_LOG`) directives into a tracing filter, without a panic.
//!
//! tracing-subscriber 0.3's directive parser slices its input at byte offsets it counts as
//! characters, so a non-ASCII directive (`if,,-,\u{a0}=,`, found by the config_parse fuzz target)
//! panics inside it instead of returning an error. Directives are targets (module paths) and
//! levels, ASCII in this crate, so anything else is refused here, naming the byte, before the
//! parser sees it.
//!
//! Span field values (`[span{field=value}]`) are matched literally, not as regular expressions:
//! a 200-byte `[log] level` with a field value full of `|` and `.` made tracing-subscriber build a
//! regex automaton past 2 GB (found by the same target after 2.1 M executions), and the
//! crate's own docs ask for regexes off on untrusted input.

use tracing_subscriber::EnvFilter;

/// The filter for `directives`, or why it is not one.
pub fn log_filter(directives: &str) -> Result<EnvFilter, String> {
    if let Some((at, c)) = directives.char_indices().find(|(_, c)| !c.is_ascii()) {
        return Err(format!(
            "'{directives}' is not a tracing filter: byte {at} is {c:?}, and directives (targets and levels) are ASCII"
        ));
    }
    EnvFilter::builder()
        .with_regex(false)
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

    /// How many `info!` events inside a span `s` with field `f` = `value` the filter lets through.
    fn events_passed(directives: &str, value: &str) -> usize {
        use std::sync::atomic::{AtomicUsize, Ordering};
        use std::sync::Arc;
        use tracing_subscriber::layer::SubscriberExt;

        struct Count(Arc<AtomicUsize>);
        impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for Count {
            fn on_event(
                &self,
                _: &tracing::Event<'_>,
                _: tracing_subscriber::layer::Context<'_, S>,
            ) {
                self.0.fetch_add(1, Ordering::SeqCst);
            }
        }
        let n = Arc::new(AtomicUsize::new(0));
        let subscriber = tracing_subscriber::registry()
            .with(log_filter(directives).unwrap())
            .with(Count(n.clone()));
        tracing::subscriber::with_default(subscriber, || {
            let span = tracing::info_span!("s", f = %value);
            let _in = span.enter();
            tracing::info!("inside");
        });
        n.load(Ordering::SeqCst)
    }

    /// Before: the value was compiled as a regex (`a|b` matched `b`), and the fuzz input
    /// `fuzz/corpus/config_parse/regress-log-level-regex` needed over 2 GB to parse.
    #[test]
    fn span_field_values_match_literally_not_as_regexes() {
        assert_eq!(events_passed("off,[s{f=a|b}]=info", "b"), 0);
        assert_eq!(events_passed("off,[s{f=a|b}]=info", "a|b"), 1);
        let fuzzed = concat!(
            "din[[[=n{[||||||||=Sheartbeht_Wtim%o",
            "...........................................................................",
            "...........................................................ut}}|=eS>7"
        );
        let _ = log_filter(fuzzed);
    }

    #[test]
    fn a_bad_ascii_directive_is_an_error() {
        let e = log_filter("aerograsp=loud").unwrap_err();
        assert!(e.contains("is not a tracing filter"), "{e}");
    }
}
