//! Reading the CSV files our own commands write (no quoted fields), by column name.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, anyhow};

/// A row: column name → value.
pub type Row = HashMap<String, String>;

/// The rows of `path`, keyed by its header.
pub fn read(path: &Path) -> anyhow::Result<Vec<Row>> {
    let text = std::fs::read_to_string(path).with_context(|| path.display().to_string())?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .ok_or_else(|| anyhow!("{} is empty", path.display()))?
        .split(',')
        .collect();
    Ok(lines
        .filter(|l| !l.is_empty())
        .map(|l| {
            header
                .iter()
                .zip(l.split(','))
                .map(|(k, v)| (k.to_string(), v.to_string()))
                .collect()
        })
        .collect())
}

/// The number in column `key` of `row`.
pub fn num(row: &Row, key: &str) -> anyhow::Result<f64> {
    row.get(key)
        .ok_or_else(|| anyhow!("no column {key}"))?
        .parse()
        .with_context(|| format!("column {key}"))
}

/// The text in column `key` of `row` ("" if absent).
pub fn text<'a>(row: &'a Row, key: &str) -> &'a str {
    row.get(key).map_or("", String::as_str)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_read_by_column_name() {
        let p = std::env::temp_dir().join(format!("smtgps-csv-{}.csv", std::process::id()));
        std::fs::write(&p, "a,b,c\n1,x,2.5\n3,y,\n").unwrap();
        let rows = read(&p).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(num(&rows[0], "c").unwrap(), 2.5);
        assert_eq!(text(&rows[1], "b"), "y");
        assert!(
            num(&rows[1], "c").is_err(),
            "an empty field is not a number"
        );
        assert!(num(&rows[0], "d").is_err());
        std::fs::remove_file(&p).ok();
    }
}
