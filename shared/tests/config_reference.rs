//! docs/config.md against the code: every key of the resolved defaults of both environments is
//! in the reference under its section, every default written there is the code's value, and
//! every documented key without a default is one that has none.

use std::collections::BTreeMap;
use std::path::Path;

use smtgps_shared::config::Config;

/// The environments, each checked against its `config show` defaults.
const ENVIRONMENTS: [&str; 2] = ["pendulum", "peg"];

/// The keys with no default value: absent from the resolved defaults, documented with `—`.
const NO_DEFAULT: [(&str, &str); 5] = [
    ("controller", "gains"),
    ("controller", "stiffness"),
    ("controller", "stiffness_vel"),
    ("controller", "final_weight"),
    ("mdgps", "iterations"),
];

/// The cell of a key with no default value.
const NONE: &str = "—";

/// What to do when the reference is wrong.
const FIX: &str = "update docs/config.md";

fn reference() -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/config.md");
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()))
}

/// Where a `## ` heading's keys live: the top level (`environment`) or a table, either for
/// every environment or for one.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Place {
    /// The table (None: the top-level keys).
    table: Option<String>,
    /// The environment the section is for (None: every one).
    environment: Option<String>,
}

impl Place {
    /// `environment`, `[run]` or `[env] (pendulum)`; None for any other heading.
    fn of(heading: &str) -> Option<Place> {
        if heading == "environment" {
            return Some(Place {
                table: None,
                environment: None,
            });
        }
        let (name, rest) = heading.strip_prefix('[')?.split_once(']')?;
        let rest = rest.trim();
        let environment = if rest.is_empty() {
            None
        } else {
            let env = rest.strip_prefix('(')?.strip_suffix(')')?.trim();
            if !ENVIRONMENTS.contains(&env) {
                return None;
            }
            Some(env.to_string())
        };
        (!name.is_empty()).then(|| Place {
            table: Some(name.to_string()),
            environment,
        })
    }

    fn applies_to(&self, environment: &str) -> bool {
        self.environment.as_deref().is_none_or(|e| e == environment)
    }
}

/// One documented key: its default cell as written.
#[derive(Debug)]
struct Row {
    key: String,
    default: String,
    line: usize,
}

/// One `## ` section of the reference.
#[derive(Debug)]
struct Section {
    heading: String,
    place: Place,
    rows: Vec<Row>,
}

/// The cells of a table line `| a | b | c |`.
fn cells(line: &str) -> Vec<&str> {
    let inner = line.trim().trim_start_matches('|').trim_end_matches('|');
    inner.split('|').map(str::trim).collect()
}

/// The sections of the reference and their rows; malformed lines go into `problems`.
fn parse(doc: &str, problems: &mut Vec<String>) -> Vec<Section> {
    let mut sections: Vec<Section> = Vec::new();
    let mut header_seen = false;
    for (i, line) in doc.lines().enumerate() {
        let n = i + 1;
        if let Some(heading) = line.strip_prefix("## ") {
            let heading = heading.trim().to_string();
            header_seen = false;
            match Place::of(&heading) {
                Some(place) => {
                    if sections.iter().any(|s| s.heading == heading) {
                        problems.push(format!(
                            "docs/config.md line {n}: `## {heading}` appears twice; {FIX}"
                        ));
                    }
                    sections.push(Section {
                        heading,
                        place,
                        rows: Vec::new(),
                    });
                }
                None => problems.push(format!(
                    "docs/config.md line {n}: `## {heading}` names no config section \
                     (`environment`, `[section]` or `[section] (pendulum)` / `(peg)`); {FIX}"
                )),
            }
            continue;
        }
        if !line.trim_start().starts_with('|') {
            continue;
        }
        let row = cells(line);
        let Some(section) = sections.last_mut() else {
            problems.push(format!(
                "docs/config.md line {n}: a table row before any `## ` section; {FIX}"
            ));
            continue;
        };
        if row == ["key", "default", "meaning"] {
            header_seen = true;
            continue;
        }
        let separator = row
            .iter()
            .all(|c| !c.is_empty() && c.chars().all(|ch| ch == '-' || ch == ':'));
        if separator {
            continue;
        }
        let heading = &section.heading;
        if !header_seen {
            problems.push(format!(
                "docs/config.md line {n}: `## {heading}`: a row before the header \
                 `| key | default | meaning |`; {FIX}"
            ));
        }
        if row.len() != 3 {
            problems.push(format!(
                "docs/config.md line {n}: `## {heading}`: a row of {} cells, not 3 \
                 (key, default, meaning; no `|` inside a cell); {FIX}",
                row.len()
            ));
            continue;
        }
        let key = row[0].trim_matches('`').trim().to_string();
        if section.rows.iter().any(|r| r.key == key) {
            problems.push(format!(
                "docs/config.md line {n}: `## {heading}`: key `{key}` appears twice; {FIX}"
            ));
            continue;
        }
        section.rows.push(Row {
            key,
            default: row[1].to_string(),
            line: n,
        });
    }
    sections
}

/// The resolved defaults of each environment (`Config::to_toml` of a file naming only it).
fn defaults() -> Vec<(&'static str, toml::Table)> {
    ENVIRONMENTS
        .iter()
        .map(|&env| {
            let text = format!("environment = \"{env}\"\n");
            let config = Config::parse(&text, Path::new("x.toml"))
                .unwrap_or_else(|e| panic!("the {env} defaults do not load: {e}"));
            let table = toml::from_str::<toml::Table>(&config.to_toml())
                .unwrap_or_else(|e| panic!("the {env} defaults do not parse back: {e}"));
            (env, table)
        })
        .collect()
}

/// The resolved keys of `defaults` by place: the top level's values under None, each table's
/// under its name.
fn by_table(defaults: &toml::Table) -> BTreeMap<Option<String>, BTreeMap<String, toml::Value>> {
    let mut out: BTreeMap<Option<String>, BTreeMap<String, toml::Value>> = BTreeMap::new();
    for (name, value) in defaults {
        match value.as_table() {
            Some(t) => {
                let keys = t.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
                out.insert(Some(name.clone()), keys);
            }
            None => {
                out.entry(None)
                    .or_default()
                    .insert(name.clone(), value.clone());
            }
        }
    }
    out
}

/// A documented default as a TOML value: the cell without its backticks, parsed as `v = …`.
fn documented_value(cell: &str) -> Result<toml::Value, String> {
    let inner = cell
        .strip_prefix('`')
        .and_then(|c| c.strip_suffix('`'))
        .ok_or_else(|| format!("`{cell}` is neither a TOML value in backticks nor {NONE}"))?;
    let mut table = toml::from_str::<toml::Table>(&format!("v = {inner}"))
        .map_err(|e| format!("`{inner}` is not a TOML value: {}", e.message()))?;
    table
        .remove("v")
        .ok_or_else(|| format!("`{inner}` is not one TOML value"))
}

/// Every disagreement between the reference `doc` and the code's defaults, in words.
fn check(doc: &str) -> Vec<String> {
    let mut problems = Vec::new();
    let sections = parse(doc, &mut problems);
    let all = defaults();
    // A section of the reference no environment has.
    for s in &sections {
        let exists = all.iter().any(|(env, d)| {
            s.place.applies_to(env)
                && match &s.place.table {
                    None => true,
                    Some(t) => d.get(t).is_some_and(toml::Value::is_table),
                }
        });
        if !exists {
            problems.push(format!(
                "docs/config.md `## {}`: no environment's resolved defaults have this section; {FIX}",
                s.heading
            ));
        }
    }
    for (env, resolved) in &all {
        let resolved = by_table(resolved);
        let mut documented: BTreeMap<Option<String>, &Section> = BTreeMap::new();
        for s in sections.iter().filter(|s| s.place.applies_to(env)) {
            if let Some(other) = documented.insert(s.place.table.clone(), s) {
                problems.push(format!(
                    "docs/config.md: `## {}` and `## {}` both document the same keys for \
                     environment {env}; {FIX}",
                    other.heading, s.heading
                ));
            }
        }
        // (a) every resolved key is documented in its section.
        for (table, keys) in &resolved {
            let shown = table
                .as_ref()
                .map_or("the top level".to_string(), |t| format!("[{t}]"));
            let Some(section) = documented.get(table) else {
                problems.push(format!(
                    "{shown} of the {env} defaults has no section in docs/config.md \
                     (keys {}); {FIX}",
                    keys.keys().cloned().collect::<Vec<_>>().join(", ")
                ));
                continue;
            };
            for (key, value) in keys {
                if !section.rows.iter().any(|r| &r.key == key) {
                    problems.push(format!(
                        "docs/config.md `## {}`: key `{key}` (code default `{value}` for \
                         {env}) is not documented; {FIX}",
                        section.heading
                    ));
                }
            }
        }
        for section in documented.values() {
            let heading = &section.heading;
            let keys = resolved.get(&section.place.table);
            let table = section.place.table.as_deref().unwrap_or("");
            for row in &section.rows {
                let (key, cell, n) = (&row.key, row.default.as_str(), row.line);
                let where_ = format!("docs/config.md line {n}, `## {heading}`, key `{key}`");
                match keys.and_then(|k| k.get(key)) {
                    // (c) a key documented without a default must have none.
                    Some(code) if cell == NONE => {
                        // The top-level `environment` is required: never a default, always there.
                        if !(section.place.table.is_none() && key == "environment") {
                            problems.push(format!(
                                "{where_}: documented with no default ({NONE}) but the code's \
                                 default for {env} is `{code}`; {FIX}"
                            ));
                        }
                    }
                    // (b) a documented default is the code's value exactly.
                    Some(code) => match documented_value(cell) {
                        Ok(doc_value) if &doc_value == code => {}
                        Ok(doc_value) => problems.push(format!(
                            "{where_}: documented default `{doc_value}` but the code's default \
                             for {env} is `{code}`; {FIX}"
                        )),
                        Err(why) => problems.push(format!(
                            "{where_}: {why} (the code's default for {env} is `{code}`); {FIX}"
                        )),
                    },
                    // (c) a documented key the defaults lack: one with no default value.
                    None => {
                        if !NO_DEFAULT.contains(&(table, key.as_str())) {
                            problems.push(format!(
                                "{where_}: documented (default {cell}) but the code has no such \
                                 key for {env}, and it is not one of the keys without a default; \
                                 {FIX}"
                            ));
                        } else if cell != NONE {
                            problems.push(format!(
                                "{where_}: documented default {cell} but the code has none (the \
                                 key is absent from the {env} defaults); write {NONE}; {FIX}"
                            ));
                        }
                    }
                }
            }
        }
    }
    problems
}

#[test]
fn the_config_reference_matches_the_code_defaults() {
    let problems = check(&reference());
    assert!(
        problems.is_empty(),
        "docs/config.md disagrees with the code ({} problems):\n{}",
        problems.len(),
        problems.join("\n")
    );
}

/// `doc` with the one line starting with `prefix` replaced by `to` (`{line}` in `to` is the
/// line as it was).
fn altered(doc: &str, prefix: &str, to: &str) -> String {
    let matching: Vec<&str> = doc.lines().filter(|l| l.starts_with(prefix)).collect();
    assert_eq!(
        matching.len(),
        1,
        "`{prefix}` starts {} lines",
        matching.len()
    );
    let line = matching[0];
    doc.replace(line, &to.replace("{line}", line))
}

#[test]
fn the_check_finds_each_kind_of_disagreement() {
    let doc = reference();
    let samples = "| `samples` | `5` |";
    assert_eq!(doc.matches(samples).count(), 1, "{samples}");

    // A changed default: both environments share [ilqr], both report it.
    let problems = check(&doc.replace(samples, "| `samples` | `6` |"));
    assert_eq!(problems.len(), 2, "{problems:#?}");
    for p in &problems {
        assert!(
            p.contains("[ilqr]")
                && p.contains("`samples`")
                && p.contains("`6`")
                && p.contains("`5`")
                && p.contains("update docs/config.md"),
            "{p}"
        );
    }

    // An integer for a float is a different value.
    let problems = check(&altered(
        &doc,
        "| `kl_step` | `1.0` |",
        "| `kl_step` | `1` | x |",
    ));
    assert!(
        !problems.is_empty() && problems.iter().all(|p| p.contains("`kl_step`")),
        "{problems:#?}"
    );

    let cases = [
        // A key of the pendulum's [env] left out.
        ("| `max_speed` |", String::new(), "`max_speed`"),
        // A key twice.
        ("| `stiffness` |", "{line}\n{line}".to_string(), "twice"),
        // No default written for a key that has one.
        (
            "| `init_var` |",
            "| `init_var` | — | x |".to_string(),
            "`init_var`",
        ),
        // A key the code does not have.
        (
            "| `stiffness` |",
            "{line}\n| `gain` | — | x |".to_string(),
            "`gain`",
        ),
        // A default written for a key that has none.
        (
            "| `iterations` |",
            "| `iterations` | `50` | x |".to_string(),
            "`iterations`",
        ),
        // Not a TOML value.
        (
            "| `threads` |",
            "| `threads` | `one` | x |".to_string(),
            "not a TOML value",
        ),
        // A `|` inside a cell.
        (
            "| `lr` |",
            "| `lr` | `0.001` | a or | b |".to_string(),
            "cells",
        ),
    ];
    for (prefix, to, expect) in cases {
        let problems = check(&altered(&doc, prefix, &to));
        assert!(
            problems.iter().any(|p| p.contains(expect))
                && problems.iter().all(|p| p.contains("update docs/config.md")),
            "{prefix} -> {to}: {problems:#?}"
        );
    }

    // An unknown section, and a section of the code's left out.
    let problems = check(&doc.replace("## [dynamics]", "## [dynamic]"));
    assert!(
        problems.iter().any(|p| p.contains("`## [dynamic]`"))
            && problems.iter().any(|p| p.contains("[dynamics] of the")),
        "{problems:#?}"
    );
}
