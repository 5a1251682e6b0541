//! From a config file to the resolved config: `--set` overrides applied to the file's text,
//! the nearest valid key named for an unknown one, and the resolved config written back as
//! TOML with every key, its value and where it came from (the built-in default, the file or
//! the command line).

use std::path::Path;

use toml_edit::{DocumentMut, Item, Table};

use super::{Config, ConfigError};

/// A `--set section.key=value` override of one key.
#[derive(Debug, Clone)]
pub struct Override {
    /// The dotted key, e.g. `policy.ewc_lambda` (a top-level key has no dot).
    pub key: String,
    /// The value as TOML (`10`, `"cem"`, `[0, 1]`); a bare word is taken as a string.
    pub value: toml_edit::Value,
}

impl Override {
    /// Parses `section.key=value`; the error says what is wrong and the form it takes.
    pub fn parse(arg: &str) -> Result<Self, String> {
        let form = "expected --set section.key=value, e.g. --set policy.ewc_lambda=10";
        let (key, value) = arg
            .split_once('=')
            .ok_or_else(|| format!("--set {arg}: no `=`; {form}"))?;
        let key = key.trim();
        let parts: Vec<&str> = key.split('.').collect();
        if key.is_empty() || parts.len() > 2 || parts.iter().any(|p| p.is_empty()) {
            return Err(format!("--set {arg}: `{key}` is not a key; {form}"));
        }
        let value = value.trim();
        let parsed = value.parse::<toml_edit::Value>().or_else(|_| {
            // A bare word (`--set search.kind=cem`) is the string it spells.
            let word = !value.is_empty()
                && value
                    .chars()
                    .all(|c| c.is_alphanumeric() || matches!(c, '-' | '_' | '.'));
            if word {
                Ok(toml_edit::Value::from(value))
            } else {
                Err(format!(
                    "--set {arg}: `{value}` is not a TOML value (a number, true/false, \"text\" or [a, b])"
                ))
            }
        })?;
        Ok(Override {
            key: key.to_string(),
            value: parsed.decorated("", ""),
        })
    }

    /// `set` followed by `run.seed = seed` when a seed is given (`--seed` wins over a `--set`
    /// of `run.seed`).
    pub fn with_seed(set: &[Override], seed: Option<u64>) -> Result<Vec<Override>, String> {
        let mut all = set.to_vec();
        if let Some(seed) = seed {
            let value = i64::try_from(seed).map_err(|_| {
                format!(
                    "--seed {seed}: a config's integers end at {} (TOML's i64)",
                    i64::MAX
                )
            })?;
            all.retain(|o| o.key != "run.seed");
            all.push(Override {
                key: "run.seed".to_string(),
                value: toml_edit::Value::from(value),
            });
        }
        Ok(all)
    }

    fn section_and_key(&self) -> (Option<&str>, &str) {
        match self.key.split_once('.') {
            Some((s, k)) => (Some(s), k),
            None => (None, &self.key),
        }
    }
}

/// `text` with the overrides applied (each key set, its section made if the file has none);
/// comments and every other line kept.
pub fn apply_overrides(
    text: &str,
    overrides: &[Override],
    file: &Path,
) -> Result<String, ConfigError> {
    if overrides.is_empty() {
        return Ok(text.to_string());
    }
    let mut doc: DocumentMut =
        text.parse()
            .map_err(|e: toml_edit::TomlError| ConfigError::Parse {
                file: file.to_path_buf(),
                message: e.to_string().trim_end().to_string(),
            })?;
    for o in overrides {
        let (section, key) = o.section_and_key();
        let table = match section {
            None => doc.as_table_mut(),
            Some(s) => {
                let item = doc
                    .as_table_mut()
                    .entry(s)
                    .or_insert_with(|| Item::Table(Table::new()));
                item.as_table_mut().ok_or_else(|| ConfigError::Invalid {
                    file: file.to_path_buf(),
                    key: o.key.clone(),
                    value: o.value.to_string(),
                    expected: format!("--set: `{s}` is not a section in the file"),
                })?
            }
        };
        table.insert(key, Item::Value(o.value.clone()));
    }
    Ok(doc.to_string())
}

/// Where a key's value came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// The built-in default (the config structs' `Default`).
    Default,
    /// The config file.
    File,
    /// A `--set` on the command line.
    Set,
}

impl Origin {
    fn word(self) -> &'static str {
        match self {
            Origin::Default => "default",
            Origin::File => "file",
            Origin::Set => "--set",
        }
    }
}

impl Config {
    /// A 64-bit fingerprint (FNV-1a) of [`Config::to_toml`]: equal for configs that load to
    /// the same values, whatever their files' comments, order or omitted defaults. A process
    /// that joins a run from another host checks with it that it has the run's config.
    pub fn fingerprint(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in self.to_toml().bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        h
    }

    /// The config as TOML: every key with its value, in the structs' order. Parsing it gives
    /// this config back.
    pub fn to_toml(&self) -> String {
        let text = match self {
            Config::Pendulum(c) => toml::to_string(c),
            Config::Peg(c) => toml::to_string(c),
        };
        // Every field of a config serialises (a joint range may be ±inf: TOML writes inf).
        text.unwrap_or_else(|e| format!("# this config does not serialise: {e}\n"))
    }

    /// The resolved config as TOML: every key, its value and a comment saying where it came
    /// from (`# default`, `# file`, `# --set`), given the file's text as written and the
    /// overrides. A run reads its run directory's copy of it as it is.
    pub fn resolved_toml(&self, file_text: &str, overrides: &[Override], source: &str) -> String {
        let written: Option<toml::Table> = toml::from_str(file_text).ok();
        let origin = |section: Option<&str>, key: &str| {
            let set = overrides
                .iter()
                .any(|o| o.section_and_key() == (section, key));
            let in_file = written.as_ref().is_some_and(|t| match section {
                None => t.contains_key(key),
                Some(s) => t
                    .get(s)
                    .and_then(|v| v.as_table())
                    .is_some_and(|t| t.contains_key(key)),
            });
            if set {
                Origin::Set
            } else if in_file {
                Origin::File
            } else {
                Origin::Default
            }
        };
        let mut doc: DocumentMut = match self.to_toml().parse() {
            Ok(d) => d,
            Err(e) => return format!("# the resolved config does not parse: {e}\n"),
        };
        doc.decor_mut().set_prefix(format!(
            "# The resolved config of {source}: every key, its value and where it came from\n\
             # (default: built in; file: {source}; --set: the command line).\n\n"
        ));
        let top: Vec<String> = doc.as_table().iter().map(|(k, _)| k.to_string()).collect();
        for name in top {
            let Some(item) = doc.as_table_mut().get_mut(&name) else {
                continue;
            };
            match item {
                Item::Value(v) => {
                    v.decor_mut()
                        .set_suffix(format!("  # {}", origin(None, &name).word()));
                }
                Item::Table(t) => {
                    let keys: Vec<String> = t.iter().map(|(k, _)| k.to_string()).collect();
                    for k in keys {
                        if let Some(Item::Value(v)) = t.get_mut(&k) {
                            v.decor_mut()
                                .set_suffix(format!("  # {}", origin(Some(&name), &k).word()));
                        }
                    }
                }
                _ => {}
            }
        }
        doc.to_string()
    }
}

/// The message of a parse error with the nearest valid name added where the parser met an
/// unknown key (`unknown field `x`, expected one of `a`, `b``) or an unknown variant.
pub(crate) fn with_suggestion(message: String, text: &str) -> String {
    let Some((unknown, expected)) = unknown_and_expected(&message) else {
        return message;
    };
    let Some(nearest) = nearest(&unknown, &expected) else {
        return message;
    };
    let section = section_of(text, &unknown);
    let dotted = |k: &str| match &section {
        Some(s) => format!("{s}.{k}"),
        None => k.to_string(),
    };
    format!(
        "{message}\n`{}` is not a key here; did you mean `{}`?",
        dotted(&unknown),
        dotted(&nearest)
    )
}

/// (`x`, [`a`, `b`]) of serde's "unknown field `x`, expected one of `a`, `b`" (or "expected
/// `a`" / "expected `a` or `b`", and the same for variants).
fn unknown_and_expected(message: &str) -> Option<(String, Vec<String>)> {
    let start = message
        .find("unknown field `")
        .map(|i| i + "unknown field `".len())
        .or_else(|| {
            message
                .find("unknown variant `")
                .map(|i| i + "unknown variant `".len())
        })?;
    let rest = &message[start..];
    let end = rest.find('`')?;
    let unknown = rest[..end].to_string();
    let after = &rest[end + 1..];
    let expected_at = after.find("expected")?;
    let line = after[expected_at..].lines().next().unwrap_or("");
    let expected: Vec<String> = line
        .split('`')
        .skip(1)
        .step_by(2)
        .map(str::to_string)
        .collect();
    (!expected.is_empty()).then_some((unknown, expected))
}

/// The section (`[name]`) under which `key` is first written in `text` (None: top level or
/// not found).
fn section_of(text: &str, key: &str) -> Option<String> {
    let mut section = None;
    for line in text.lines() {
        let t = line.trim();
        if let Some(name) = t.strip_prefix('[').and_then(|r| r.split(']').next()) {
            section = Some(name.trim().to_string());
            continue;
        }
        if t.split('=').next().map(str::trim) == Some(key) && t.contains('=') {
            return section;
        }
    }
    None
}

/// The candidate nearest to `word` by edit distance, if one is near enough to be a slip (at
/// most a third of the longer word's letters, and at least one).
fn nearest(word: &str, candidates: &[String]) -> Option<String> {
    candidates
        .iter()
        .map(|c| (edit_distance(word, c), c))
        .min_by_key(|(d, _)| *d)
        .filter(|(d, c)| *d <= (word.len().max(c.len()) / 3).max(1))
        .map(|(_, c)| c.clone())
}

/// Levenshtein distance (insertions, deletions and substitutions of one character).
fn edit_distance(a: &str, b: &str) -> usize {
    let (a, b): (Vec<char>, Vec<char>) = (a.chars().collect(), b.chars().collect());
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.iter().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let next = (diagonal + usize::from(ca != cb))
                .min(row[j] + 1)
                .min(row[j + 1] + 1);
            diagonal = row[j + 1];
            row[j + 1] = next;
        }
    }
    row[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edit_distance_counts_single_character_edits() {
        assert_eq!(edit_distance("", "abc"), 3);
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        assert_eq!(edit_distance("ewc_lambd", "ewc_lambda"), 1);
        assert_eq!(edit_distance("same", "same"), 0);
        let c = ["lr".to_string(), "ewc_lambda".to_string()];
        assert_eq!(nearest("ewc_lamda", &c).as_deref(), Some("ewc_lambda"));
        assert_eq!(nearest("zzzzzzzz", &c), None);
    }

    #[test]
    fn an_override_takes_toml_values_and_bare_words() {
        let o = Override::parse("policy.ewc_lambda=10").unwrap();
        assert_eq!(o.key, "policy.ewc_lambda");
        assert_eq!(o.value.as_integer(), Some(10));
        let o = Override::parse("search.kind=cem").unwrap();
        assert_eq!(o.value.as_str(), Some("cem"));
        let o = Override::parse("run.task_order=[1, 0]").unwrap();
        assert_eq!(o.value.as_array().map(|a| a.len()), Some(2));
        for bad in ["policy.ewc_lambda", "=3", "a.b.c=1", "policy.lr=1 2 3"] {
            assert!(Override::parse(bad).is_err(), "{bad}");
        }
    }
}
