//! Configuration: the typed sections (`types`, shared with the link author), and loading a TOML
//! file into them with every problem reported at once, each with its line and dotted key.
//!
//! Loading works key by key against the default `config.toml` (embedded at build time, and the
//! schema's documentation): a key the default lacks is unknown, a key the user lacks is missing,
//! and each user value is tried in place of the default one, so one bad value never hides the
//! next. What survives is deserialized into [`Config`] and range-checked ([`validate`]).

mod address;
pub mod check;
mod lines;
mod log_filter;
mod types;
mod validate;

use std::fmt;
use std::path::{Path, PathBuf};

pub use address::{parse_address, Address};
pub use lines::KeyLines;
pub use log_filter::log_filter;
pub use types::*;
pub use validate::{validate, Violation};

/// The default configuration (the repository's `config.toml`), which documents every key.
pub const DEFAULT_TOML: &str = include_str!("../../config.toml");

/// Keys a file may leave out: they came after configs were deployed, and their default
/// (config.toml's value) keeps the old behaviour or the safe one, so an older file still loads.
/// Every other key must be set, so that no value is a silent fallback.
pub const OPTIONAL_KEYS: [&str; 2] = ["vio.source_sysid", "vio.allow_remote"];

/// Where `run` and `check-config` look when no file is given, in order.
pub const SEARCH_PATHS: [&str; 2] = ["config.toml", "/etc/aerograsp/config.toml"];

/// One thing wrong with a config file.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    /// 1-based line, when the problem has a place in the file.
    pub line: Option<usize>,
    /// Dotted key path (`link.compid`), when the problem is about one key.
    pub field: Option<String>,
    pub message: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if let Some(line) = self.line {
            write!(f, "line {line}: ")?;
        }
        if let Some(field) = &self.field {
            write!(f, "{field}: ")?;
        }
        f.write_str(&self.message)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("config: no config file found (looked at {looked})")]
    NotFound { looked: String },
    #[error("config: cannot read '{}': {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config: '{}' has {} problem(s)", path.display(), problems.len())]
    Invalid {
        path: PathBuf,
        problems: Vec<Problem>,
    },
}

impl ConfigError {
    /// Every problem on its own line, as `FILE:LINE: FIELD: message` (the form editors jump to).
    pub fn report(&self) -> String {
        match self {
            ConfigError::Invalid { path, problems } => {
                let mut out = String::new();
                for p in problems {
                    out.push_str(&path.display().to_string());
                    if let Some(line) = p.line {
                        out.push_str(&format!(":{line}"));
                    }
                    out.push_str(": ");
                    if let Some(field) = &p.field {
                        out.push_str(field);
                        out.push_str(": ");
                    }
                    out.push_str(&p.message);
                    out.push('\n');
                }
                out
            }
            other => format!("{other}\n"),
        }
    }
}

/// Picks the file to load: `explicit` if given (it must exist), else the first of
/// [`SEARCH_PATHS`] that exists.
pub fn find(explicit: Option<&Path>) -> Result<PathBuf, ConfigError> {
    if let Some(path) = explicit {
        if path.exists() {
            return Ok(path.to_path_buf());
        }
        return Err(ConfigError::NotFound {
            looked: path.display().to_string(),
        });
    }
    for candidate in SEARCH_PATHS {
        let path = Path::new(candidate);
        if path.exists() {
            return Ok(path.to_path_buf());
        }
    }
    let cwd = std::env::current_dir()
        .map(|d| d.display().to_string())
        .unwrap_or_default();
    Err(ConfigError::NotFound {
        looked: format!("{cwd}/{}, {}", SEARCH_PATHS[0], SEARCH_PATHS[1]),
    })
}

/// Reads and checks one file.
pub fn load(path: &Path) -> Result<Config, ConfigError> {
    let source = match std::fs::read_to_string(path) {
        Ok(s) => s,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ConfigError::NotFound {
                looked: path.display().to_string(),
            })
        }
        Err(source) => {
            return Err(ConfigError::Read {
                path: path.to_path_buf(),
                source,
            })
        }
    };
    parse(&source).map_err(|problems| ConfigError::Invalid {
        path: path.to_path_buf(),
        problems,
    })
}

/// Parses and checks a config document; on failure, every problem found, in line order.
pub fn parse(source: &str) -> Result<Config, Vec<Problem>> {
    let user: toml::Table = match source.parse() {
        Ok(t) => t,
        Err(e) => {
            let e: toml::de::Error = e;
            let line = e.span().map(|s| line_of_offset(source, s.start));
            return Err(vec![Problem {
                line,
                field: None,
                message: syntax_message(&e, source),
            }]);
        }
    };
    let defaults: toml::Table = match DEFAULT_TOML.parse() {
        Ok(t) => t,
        Err(e) => {
            let e: toml::de::Error = e;
            return Err(vec![Problem {
                line: None,
                field: None,
                message: format!("built-in default config does not parse: {}", e.message()),
            }]);
        }
    };
    let lines = KeyLines::scan(source);
    let mut walk = Walk {
        lines: &lines,
        accepted: defaults.clone(),
        problems: Vec::new(),
        reported: Vec::new(),
        leaves: Vec::new(),
    };
    walk.table(&defaults, &user, &mut Vec::new());
    let leaves = std::mem::take(&mut walk.leaves);
    walk.accept(&leaves);
    let Walk {
        accepted,
        mut problems,
        reported,
        ..
    } = walk;

    match toml::Value::Table(accepted).try_into::<Config>() {
        Ok(cfg) => {
            for v in validate(&cfg) {
                if reported.contains(&v.path) {
                    continue;
                }
                problems.push(Problem {
                    line: lines.line_of(&v.path),
                    field: Some(v.path),
                    message: v.message,
                });
            }
            if problems.is_empty() {
                return Ok(cfg);
            }
        }
        Err(e) => problems.push(Problem {
            line: None,
            field: None,
            message: e.message().to_string(),
        }),
    }
    problems.sort_by_key(|p| p.line.unwrap_or(0));
    Err(problems)
}

struct Walk<'a> {
    lines: &'a KeyLines,
    /// The defaults with every user value that passed substituted in.
    accepted: toml::Table,
    problems: Vec<Problem>,
    /// Paths already reported (their default stays in `accepted`), not validated again.
    reported: Vec<String>,
    /// The user's values for known keys, in document order, still to be tried.
    leaves: Vec<Leaf>,
}

struct Leaf {
    path: Vec<String>,
    value: toml::Value,
}

impl Walk<'_> {
    fn table(&mut self, schema: &toml::Table, user: &toml::Table, path: &mut Vec<String>) {
        for (key, value) in user {
            path.push(key.clone());
            match (schema.get(key), value) {
                (None, _) => {
                    let known: Vec<&str> = schema.keys().map(String::as_str).collect();
                    let place = if path.len() > 1 {
                        format!("in [{}]", path[..path.len() - 1].join("."))
                    } else {
                        "at the top level".to_string()
                    };
                    self.problem(
                        path,
                        format!("unknown key '{key}' {place} (known: {})", known.join(", ")),
                    );
                }
                (Some(toml::Value::Table(sub_schema)), toml::Value::Table(sub_user)) => {
                    self.table(sub_schema, sub_user, path);
                }
                (Some(_), value) => self.leaves.push(Leaf {
                    path: path.clone(),
                    value: value.clone(),
                }),
            }
            path.pop();
        }
        for (key, default) in schema {
            if user.contains_key(key) {
                continue;
            }
            path.push(key.clone());
            let dotted = path.join(".");
            if OPTIONAL_KEYS.contains(&dotted.as_str()) {
                // `accepted` started as the defaults, so the default stays.
                path.pop();
                continue;
            }
            let message = match default {
                toml::Value::Table(_) => format!("missing table [{dotted}]"),
                other => format!("missing key (every key must be set; the default is {other})"),
            };
            self.problem(path, message);
            path.pop();
        }
    }

    /// Tries the user's values in place of the defaults, in document order, keeping each one with
    /// which `Config` still deserializes and reporting each one it does not (the error names the
    /// type or variant wanted and the value given). The outcome is that of trying them one at a
    /// time, but a run of good values is tried at once and a failing run is halved: a whole
    /// config costs one deserialization instead of one per key (187), which a fuzzer feels.
    fn accept(&mut self, leaves: &[Leaf]) {
        if leaves.is_empty() {
            return;
        }
        let mut candidate = self.accepted.clone();
        for leaf in leaves {
            set_path(&mut candidate, &leaf.path, leaf.value.clone());
        }
        match toml::Value::Table(candidate.clone()).try_into::<Config>() {
            Ok(_) => self.accepted = candidate,
            Err(e) => match leaves {
                [leaf] => self.problem(&leaf.path, e.message().to_string()),
                _ => {
                    let (first, rest) = leaves.split_at(leaves.len() / 2);
                    self.accept(first);
                    self.accept(rest);
                }
            },
        }
    }

    fn problem(&mut self, path: &[String], message: String) {
        let dotted = path.join(".");
        self.problems.push(Problem {
            line: self.lines.line_of(&dotted),
            field: Some(display_path(path)),
            message,
        });
        self.reported.push(dotted);
    }
}

/// A key path as TOML would write it: bare segments as they are, any other (an empty key, one
/// with a dot or a space) quoted, so the field a problem names is never empty or ambiguous.
fn display_path(path: &[String]) -> String {
    let bare = |k: &str| {
        !k.is_empty()
            && k.chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
    };
    path.iter()
        .map(|k| if bare(k) { k.clone() } else { format!("{k:?}") })
        .collect::<Vec<_>>()
        .join(".")
}

fn set_path(table: &mut toml::Table, path: &[String], value: toml::Value) {
    let Some((last, parents)) = path.split_last() else {
        return;
    };
    let mut current = table;
    for key in parents {
        let entry = current
            .entry(key.clone())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        if !entry.is_table() {
            *entry = toml::Value::Table(toml::Table::new());
        }
        let toml::Value::Table(next) = entry else {
            return;
        };
        current = next;
    }
    current.insert(last.clone(), value);
}

/// toml's text for a syntax error. Some come with none (a NUL in a comment, say: `e.message()` is
/// empty), and a problem must say what is wrong, so those name the column and the character.
fn syntax_message(e: &toml::de::Error, source: &str) -> String {
    if !e.message().trim().is_empty() {
        return e.message().to_string();
    }
    let Some(at) = e.span().map(|s| s.start.min(source.len())) else {
        return "invalid TOML".to_string();
    };
    let (Some(head), Some(rest)) = (source.get(..at), source.get(at..)) else {
        return "invalid TOML".to_string();
    };
    let before = &head[head.rfind('\n').map_or(0, |i| i + 1)..];
    let column = before.chars().count() + 1;
    match rest.chars().next() {
        Some(c) => format!("invalid TOML at column {column} (character {c:?})"),
        None => format!("invalid TOML at column {column} (end of file)"),
    }
}

fn line_of_offset(source: &str, offset: usize) -> usize {
    let end = offset.min(source.len());
    source.as_bytes()[..end]
        .iter()
        .filter(|b| **b == b'\n')
        .count()
        + 1
}

/// The control socket path: `control.socket_path`, else `$XDG_RUNTIME_DIR/aerograsp.sock`, else
/// `/run/aerograsp/control.sock` (systemd's RuntimeDirectory).
pub fn socket_path(cfg: &ControlConfig) -> PathBuf {
    if !cfg.socket_path.is_empty() {
        return PathBuf::from(&cfg.socket_path);
    }
    match std::env::var_os("XDG_RUNTIME_DIR") {
        Some(dir) if !dir.is_empty() => Path::new(&dir).join("aerograsp.sock"),
        _ => PathBuf::from("/run/aerograsp/control.sock"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_syntax_error_without_text_still_says_what_is_wrong() {
        // toml gives no message for a NUL in a comment (found by fuzz/config_parse).
        let problems = parse("# a\0b\nx = 1\n").unwrap_err();
        assert_eq!(problems.len(), 1);
        assert_eq!(problems[0].line, Some(1));
        let m = &problems[0].message;
        assert!(m.starts_with("invalid TOML at column "), "{m:?}");
    }

    #[test]
    fn the_default_config_passes() {
        let cfg = parse(DEFAULT_TOML).unwrap_or_else(|p| panic!("{p:?}"));
        assert_eq!(cfg.link.compid, 191);
    }

    #[test]
    fn grasp_problems_name_their_keys() {
        let src = DEFAULT_TOML
            .replace("settle_s = 1.5", "settle_s = 25.0")
            .replace(
                "search_path_m = [[0.0, 0.0], [1.5, 0.0], [1.5, 1.0], [0.0, 1.0]]",
                "search_path_m = []",
            )
            .replace("track_max_age_s = 0.5", "track_max_age_s = 3.0")
            .replace("heartbeat_timeout_s = 3.5", "heartbeat_timeout_s = 0.8");
        let problems = parse(&src).unwrap_err();
        let fields: Vec<_> = problems.iter().filter_map(|p| p.field.as_deref()).collect();
        for want in [
            "grasp.settle_s",
            "grasp.search_path_m",
            "grasp.track_max_age_s",
            "link.heartbeat_timeout_s",
            "link.link_timeout_s",
        ] {
            assert!(fields.contains(&want), "{want} not in {problems:?}");
        }
    }

    #[test]
    fn reports_every_problem_with_line_and_field() {
        let src = DEFAULT_TOML
            .replace("compid = 191", "compid = 1")
            .replace("heartbeat_hz = 1.0", "heartbeat_hz = \"fast\"")
            .replace(
                "input_frame = \"enu_flu\"",
                "input_frame = \"enu\"\nbogus = 3",
            )
            .replace("rate_hz = 50.0", "rate_hz = 0.0");
        let problems = parse(&src).unwrap_err();
        let find = |field: &str| {
            problems
                .iter()
                .find(|p| p.field.as_deref() == Some(field))
                .unwrap_or_else(|| panic!("no problem for {field} in {problems:?}"))
        };
        let line_of = |needle: &str| src.lines().position(|l| l.starts_with(needle)).unwrap() + 1;
        assert_eq!(find("link.compid").line, Some(line_of("compid = 1")));
        assert!(find("link.compid").message.contains("must not be 1"));
        assert_eq!(
            find("link.heartbeat_hz").line,
            Some(line_of("heartbeat_hz"))
        );
        assert!(find("link.heartbeat_hz").message.contains("fast"));
        assert_eq!(find("vio.input_frame").line, Some(line_of("input_frame")));
        assert_eq!(find("vio.bogus").line, Some(line_of("bogus")));
        assert!(find("vio.bogus").message.contains("unknown key 'bogus'"));
        assert_eq!(
            find("offboard.rate_hz").line,
            Some(line_of("rate_hz = 0.0"))
        );
        assert_eq!(problems.len(), 5, "{problems:#?}");
    }

    #[test]
    fn missing_keys_point_at_their_table() {
        let src = DEFAULT_TOML.replace("hover_s = 20.0\n", "");
        let problems = parse(&src).unwrap_err();
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert_eq!(problems[0].field.as_deref(), Some("mission.hover_s"));
        let header = src.lines().position(|l| l == "[mission]").unwrap() + 1;
        assert_eq!(problems[0].line, Some(header));
    }

    #[test]
    fn syntax_errors_have_a_line() {
        let src = "[link]\naddress = \"udpin:0.0.0.0:1\"\nsysid = = 3\n";
        let problems = parse(src).unwrap_err();
        assert_eq!(problems[0].line, Some(3), "{problems:?}");
    }

    #[test]
    fn odd_shapes_are_reported_not_panicked_on() {
        // An unknown table, a table given as a value, an inline table with a bad field.
        let start = DEFAULT_TOML.find("[link.signing]").unwrap();
        let end = DEFAULT_TOML.find("[vio]").unwrap();
        let without_signing = format!("{}{}", &DEFAULT_TOML[..start], &DEFAULT_TOML[end..]);
        let src = without_signing
            .replace("[log]\n", "[extra]\nx = 1\n\n[log]\n")
            .replace(
                "timesync_hz = 10.0",
                "timesync_hz = 10.0\nsigning = { enabled = \"no\", key_file = \"\", link_id = 0 }",
            )
            .replace("[mission]\n", "mission = 3\n[mission_old]\n");
        let problems = parse(&src).unwrap_err();
        let field = |f: &str| problems.iter().find(|p| p.field.as_deref() == Some(f));
        let line_of = |needle: &str| src.lines().position(|l| l.starts_with(needle)).unwrap() + 1;
        assert_eq!(
            field("extra").and_then(|p| p.line),
            Some(line_of("[extra]")),
            "{problems:#?}"
        );
        let signing = field("link.signing.enabled").expect("inline table field");
        assert_eq!(signing.line, Some(line_of("signing = {")));
        assert!(field("mission_old").is_some(), "{problems:#?}");
    }

    /// Found by the config_parse fuzz target (`''= 1`): an empty key was reported with an empty
    /// field name, which names nothing a user could find.
    #[test]
    fn an_unknown_key_that_is_not_bare_is_named_quoted() {
        let src = format!("''= 1\n\"a.b\" = 2\n{DEFAULT_TOML}");
        let problems = parse(&src).unwrap_err();
        let fields: Vec<_> = problems.iter().filter_map(|p| p.field.clone()).collect();
        assert!(fields.contains(&"\"\"".to_string()), "{problems:#?}");
        assert!(fields.contains(&"\"a.b\"".to_string()), "{problems:#?}");
        assert!(problems.iter().all(|p| p.field.as_deref() != Some("")));
        let empty = problems
            .iter()
            .find(|p| p.field.as_deref() == Some("\"\""))
            .unwrap();
        assert_eq!(empty.line, Some(1), "{empty:?}");
    }

    #[test]
    fn optional_vio_keys_may_be_left_out() {
        let src = DEFAULT_TOML
            .replace("source_sysid = 0\n", "")
            .replace("allow_remote = false\n", "");
        assert_ne!(src, DEFAULT_TOML);
        let cfg = parse(&src).unwrap_or_else(|p| panic!("{p:?}"));
        assert_eq!((cfg.vio.source_sysid, cfg.vio.allow_remote), (0, false));
        let src = DEFAULT_TOML.replace("source_sysid = 0", "source_sysid = 300");
        let problems = parse(&src).unwrap_err();
        assert_eq!(problems[0].field.as_deref(), Some("vio.source_sysid"));
    }

    #[test]
    fn a_vio_port_beyond_loopback_needs_allow_remote() {
        let open = DEFAULT_TOML.replace("udpin:127.0.0.1:14600", "udpin:0.0.0.0:14600");
        let problems = parse(&open).unwrap_err();
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert_eq!(problems[0].field.as_deref(), Some("vio.address"));
        assert!(
            problems[0].message.contains("vio.allow_remote"),
            "{}",
            problems[0].message
        );
        let allowed = open.replace("allow_remote = false", "allow_remote = true");
        assert!(parse(&allowed).is_ok());
        let tcp = DEFAULT_TOML.replace("udpin:127.0.0.1:14600", "tcpin:[::]:14600");
        assert!(parse(&tcp).is_err());
        let v6_loopback = DEFAULT_TOML.replace("udpin:127.0.0.1:14600", "udpin:[::1]:14600");
        assert!(parse(&v6_loopback).is_ok());
    }

    #[test]
    fn signing_needs_a_key_file() {
        let src = DEFAULT_TOML.replace("enabled = false", "enabled = true");
        let problems = parse(&src).unwrap_err();
        assert_eq!(problems[0].field.as_deref(), Some("link.signing.key_file"));
    }
}
