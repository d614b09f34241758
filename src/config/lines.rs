//! Where each key of a TOML document sits: a map from dotted key path (`link.signing.key_file`)
//! to its 1-based line, so that validation errors found on the typed [`super::Config`] (which has
//! no spans) can still point at the line a user must edit. The scanner understands what our
//! config files use — `[table]` headers, `key = value` lines, dotted and quoted keys, comments,
//! multi-line strings and arrays — and is only asked for lines, never for values (the real
//! parse is `toml`'s). (Deserializing into `toml::Spanned` keys was tried: toml 0.8 cannot
//! give a span inside its private datetime map, so one datetime value would cost every line.)

use std::collections::HashMap;

/// Dotted key path → 1-based line number of its `key =` line (or `[header]` for a table).
#[derive(Debug, Default, Clone)]
pub struct KeyLines {
    lines: HashMap<String, usize>,
}

impl KeyLines {
    pub fn scan(source: &str) -> KeyLines {
        let mut lines = HashMap::new();
        let mut table: Vec<String> = Vec::new();
        // Inside a value that spans lines: a multi-line string (its closing quote) or an array
        // (its bracket depth).
        let mut open_string: Option<&'static str> = None;
        let mut bracket_depth: i32 = 0;
        for (index, raw) in source.lines().enumerate() {
            let line_no = index + 1;
            let line = raw.trim();
            if let Some(close) = open_string {
                if line.contains(close) {
                    open_string = None;
                }
                continue;
            }
            if bracket_depth > 0 {
                bracket_depth += bracket_balance(line);
                continue;
            }
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            if let Some(header) = line.strip_prefix("[[").and_then(|l| l.split("]]").next()) {
                table = split_key(header);
                lines.entry(table.join(".")).or_insert(line_no);
                continue;
            }
            if let Some(header) = line.strip_prefix('[').and_then(|l| l.split(']').next()) {
                table = split_key(header);
                lines.entry(table.join(".")).or_insert(line_no);
                continue;
            }
            let Some((key, value)) = split_assignment(line) else {
                continue;
            };
            let mut path = table.clone();
            path.extend(split_key(key));
            lines.entry(path.join(".")).or_insert(line_no);
            let value = value.trim_start();
            for quote in ["\"\"\"", "'''"] {
                if let Some(rest) = value.strip_prefix(quote) {
                    if !rest.contains(quote) {
                        open_string = Some(quote);
                    }
                }
            }
            if value.starts_with('[') {
                bracket_depth = bracket_balance(value).max(0);
            }
        }
        KeyLines { lines }
    }

    /// The line of `path`, or of its closest enclosing table that has one.
    pub fn line_of(&self, path: &str) -> Option<usize> {
        let mut path = path;
        loop {
            if let Some(line) = self.lines.get(path) {
                return Some(*line);
            }
            path = &path[..path.rfind('.')?];
        }
    }

    /// The line of `path` itself, without falling back to a table.
    pub fn exact(&self, path: &str) -> Option<usize> {
        self.lines.get(path).copied()
    }
}

/// `a."b.c".d` → `["a", "b.c", "d"]`.
fn split_key(key: &str) -> Vec<String> {
    let mut parts = Vec::new();
    let mut current = String::new();
    let mut quote: Option<char> = None;
    for c in key.chars() {
        match (quote, c) {
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, '.') => parts.push(std::mem::take(&mut current).trim().to_string()),
            (_, c) => current.push(c),
        }
    }
    parts.push(current.trim().to_string());
    parts
}

/// Splits `key = value` at the first `=` outside quotes.
fn split_assignment(line: &str) -> Option<(&str, &str)> {
    let mut quote: Option<char> = None;
    for (i, c) in line.char_indices() {
        match (quote, c) {
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, '=') => return Some((&line[..i], &line[i + 1..])),
            _ => {}
        }
    }
    None
}

/// `[` minus `]` outside strings and comments.
fn bracket_balance(text: &str) -> i32 {
    let mut depth = 0;
    let mut quote: Option<char> = None;
    for c in text.chars() {
        match (quote, c) {
            (None, '#') => break,
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, '[') => depth += 1,
            (None, ']') => depth -= 1,
            _ => {}
        }
    }
    depth
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_keys_tables_and_skips_multiline_values() {
        let src = "# c\n[a]\nx = 1\n\"q.k\" = 2\narr = [\n  1,\n  2,\n]\ns = \"\"\"\nz = 3\n\"\"\"\n[a.b]\ny.z = 'v'\nt = { u = 1 }\nd = 1979-05-27T07:32:00Z\n";
        let lines = KeyLines::scan(src);
        assert_eq!(lines.exact("a"), Some(2));
        assert_eq!(lines.exact("a.x"), Some(3));
        assert_eq!(lines.exact("a.q.k"), Some(4));
        assert_eq!(lines.exact("a.arr"), Some(5));
        assert_eq!(lines.exact("a.s"), Some(9));
        assert_eq!(
            lines.exact("a.z"),
            None,
            "a line inside a multi-line string is no key"
        );
        assert_eq!(lines.exact("a.b"), Some(12));
        assert_eq!(lines.exact("a.b.y.z"), Some(13));
        assert_eq!(
            lines.line_of("a.b.t.u"),
            Some(14),
            "inline table keys fall back to its line"
        );
        assert_eq!(lines.exact("a.b.d"), Some(15));
        assert_eq!(lines.line_of("a.b.missing"), Some(12));
        assert_eq!(lines.line_of("nothing.here"), None);
    }
}
