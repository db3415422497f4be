//! `KEY=VALUE` overrides of TOML tables: an actor's `--set`, the pipeline's stage tables and the
//! ablation's rows all change configs through these two functions.

/// Sets the dotted `key` (`table.field`, tables created on the way) to `value` in `table`.
pub fn toml_set(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<(), String> {
    let path: Vec<&str> = key.trim().split('.').collect();
    if path.iter().any(|p| p.is_empty()) {
        return Err(format!("`{key}`: the key has an empty part"));
    }
    let (last, tables) = path.split_last().expect("split yields at least one part");
    let mut at = table;
    for part in tables {
        let entry = at.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        at = entry.as_table_mut().ok_or_else(|| format!("`{key}`: `{part}` is not a table"))?;
    }
    at.insert(last.to_string(), value);
    Ok(())
}

/// Applies `KEY=VALUE` to `table`: the value in TOML syntax (`10`, `true`, `"one-hot"`), or else
/// taken as a string (`one-hot`).
pub fn toml_override(table: &mut toml::Table, item: &str) -> Result<(), String> {
    let (key, raw) = item.split_once('=').ok_or("expected KEY=VALUE, e.g. signal.min_green_s=10")?;
    let raw = raw.trim();
    let value = toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_owned()));
    toml_set(table, key, value)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_set_dotted_keys_in_toml_syntax_or_as_strings() {
        let mut t: toml::Table = toml::from_str("[signal]\nmin_green_s = 1\n").unwrap();
        toml_override(&mut t, "signal.min_green_s=10").unwrap();
        toml_override(&mut t, "observation.phase_encoding=one-hot").unwrap();
        toml_override(&mut t, "a.b.c = true").unwrap();
        assert_eq!(t["signal"]["min_green_s"].as_integer(), Some(10));
        assert_eq!(t["observation"]["phase_encoding"].as_str(), Some("one-hot"));
        assert_eq!(t["a"]["b"]["c"].as_bool(), Some(true));
        assert!(toml_override(&mut t, "signal.min_green_s.x=1").unwrap_err().contains("not a table"));
        assert!(toml_override(&mut t, "no-equals").is_err());
        assert!(toml_override(&mut t, "a..b=1").unwrap_err().contains("empty part"));
    }
}
