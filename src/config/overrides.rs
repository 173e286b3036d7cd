//! Command-line overrides of experiment keys (`--set KEY=VALUE`).
//!
//! A key is a dotted path into the experiment file, as validation errors name it:
//! `backend.window`, `sensor.noise_sigma`, `motion.noise_sigma[2]`,
//! `variants.define.w5.window`. An override is written into the parsed TOML of the file
//! (creating missing tables), and the result is deserialised and validated by the same code
//! as the file itself, so an unknown key, a value of the wrong type or a value that makes no
//! sense is refused exactly as it would be in the file, with the key named.
//!
//! A value is read as a TOML value (`20`, `0.05`, `true`, `"random"`, `[0.1, 0.1, 0.02]`);
//! anything that is not one is taken as a string, so `world.kind=random` needs no quotes.

use super::{Config, Experiment};
use crate::error::{Error, Result};
use std::path::Path;
use toml::{Table, Value};

/// One override: a key and the value it takes.
pub type Set = (String, Value);

/// One step of a key: a table field or an array index.
#[derive(Debug, Clone, PartialEq)]
enum Segment {
    Field(String),
    Index(usize),
}

/// Splits `backend.lm.max_iterations` or `motion.noise_sigma[2]` into its steps.
fn segments(key: &str) -> std::result::Result<Vec<Segment>, String> {
    let mut out = Vec::new();
    for part in key.split('.') {
        let (name, mut rest) = match part.find('[') {
            Some(i) => (&part[..i], &part[i..]),
            None => (part, ""),
        };
        if name.is_empty()
            || !name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        {
            return Err(format!(
                "`{part}` is not a key (letters, digits, `_`, `-`; `.` between keys, `[i]` for an array element)"
            ));
        }
        out.push(Segment::Field(name.to_string()));
        while !rest.is_empty() {
            let index = rest
                .strip_prefix('[')
                .and_then(|r| r.split_once(']'))
                .and_then(|(i, r)| i.parse::<usize>().ok().map(|i| (i, r)));
            let Some((i, r)) = index else {
                return Err(format!(
                    "`{part}`: an array index is written `[0]`, `[1]`, …"
                ));
            };
            out.push(Segment::Index(i));
            rest = r;
        }
    }
    Ok(out)
}

/// Writes `value` at `key` into `table`, creating the tables on the way that do not exist
/// yet (an unknown one is then refused by deserialisation, like in the file).
fn set_in(table: &mut Table, key: &str, value: Value) -> std::result::Result<(), String> {
    let path = segments(key)?;
    let mut slot: &mut Value = match path.first() {
        Some(Segment::Field(name)) => table
            .entry(name.clone())
            .or_insert_with(|| Value::Table(Table::new())),
        _ => return Err("is empty".into()),
    };
    let mut walked = match path.first() {
        Some(Segment::Field(name)) => name.clone(),
        _ => String::new(),
    };
    for segment in &path[1..] {
        slot = match segment {
            Segment::Field(name) => match slot {
                Value::Table(t) => t
                    .entry(name.clone())
                    .or_insert_with(|| Value::Table(Table::new())),
                other => return Err(format!("`{walked}` is a {}, not a table", other.type_str())),
            },
            Segment::Index(i) => match slot {
                Value::Array(a) => {
                    let len = a.len();
                    a.get_mut(*i).ok_or_else(|| {
                        format!("`{walked}` has {len} elements; there is no [{i}]")
                    })?
                }
                other => {
                    return Err(format!(
                        "`{walked}` is a {}, not an array",
                        other.type_str()
                    ))
                }
            },
        };
        walked = match segment {
            Segment::Field(name) => format!("{walked}.{name}"),
            Segment::Index(i) => format!("{walked}[{i}]"),
        };
    }
    *slot = value;
    Ok(())
}

/// Reads one value: TOML if it parses as a TOML value, otherwise the text as a string.
pub fn parse_value(text: &str) -> Value {
    let text = text.trim();
    toml::from_str::<Table>(&format!("v = {text}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| Value::String(text.to_string()))
}

/// Splits `V1,V2,…` at the commas that are not inside brackets, braces or quotes, so that
/// `[0.1, 0.1, 0.02],[0.2, 0.2, 0.04]` is two values.
pub fn split_values(text: &str) -> Vec<&str> {
    let mut out = Vec::new();
    let (mut depth, mut quote, mut start) = (0i32, None::<char>, 0);
    for (i, c) in text.char_indices() {
        match (quote, c) {
            (Some(q), c) if c == q => quote = None,
            (Some(_), _) => {}
            (None, '"' | '\'') => quote = Some(c),
            (None, '[' | '{') => depth += 1,
            (None, ']' | '}') => depth -= 1,
            (None, ',') if depth == 0 => {
                out.push(&text[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    out.push(&text[start..]);
    out
}

/// A value as a person reads it: strings without quotes, everything else as TOML.
pub fn display_value(value: &Value) -> String {
    match value {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// `key=value, key=value` for messages and labels.
pub fn describe_sets(sets: &[Set]) -> String {
    sets.iter()
        .map(|(k, v)| format!("{k}={}", display_value(v)))
        .collect::<Vec<_>>()
        .join(", ")
}

impl Experiment {
    /// Parses and validates experiment text with `sets` written into it.
    ///
    /// The file is first parsed alone against the schema, so that its own mistakes keep
    /// their line and column. Each override is then written into the parsed TOML and the
    /// whole is deserialised again, so an unknown key or a value of the wrong type is
    /// reported naming the override's key; finally the experiment is validated as any file
    /// is, and a value that makes no sense (in itself or together with others) is reported
    /// naming its key and the overrides in force. Without overrides this is
    /// [`Experiment::from_str`].
    pub fn with_overrides(path: &Path, text: &str, sets: &[Set]) -> Result<Self> {
        if sets.is_empty() {
            return Self::from_str(path, text);
        }
        let file_alone = Self::parse_config(path, text)?;
        let mut table: Table = toml::from_str(text).map_err(|e| Error::Parse {
            path: path.to_path_buf(),
            line: 1,
            column: 1,
            message: e.message().trim().to_string(),
        })?;
        let mut config = file_alone;
        for (key, value) in sets {
            let invalid = |reason: String| Error::Invalid {
                path: path.to_path_buf(),
                key: key.clone(),
                reason: format!("--set {key}={}: {reason}", display_value(value)),
            };
            set_in(&mut table, key, value.clone()).map_err(invalid)?;
            config = Value::Table(table.clone())
                .try_into::<Config>()
                .map_err(|e| invalid(e.message().trim().to_string()))?;
        }
        Self::from_config(path, config).map_err(|e| match e {
            Error::Invalid { path, key, reason } => Error::Invalid {
                path,
                key,
                reason: format!("{reason} (with --set {})", describe_sets(sets)),
            },
            other => other,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::{LmConfig, SEED_TOML as SEED};
    use super::*;

    fn with(sets: &[(&str, &str)]) -> Result<Experiment> {
        let sets: Vec<Set> = sets
            .iter()
            .map(|(k, v)| (k.to_string(), parse_value(v)))
            .collect();
        Experiment::with_overrides(Path::new("exp/seed.toml"), SEED, &sets)
    }

    fn file(text: &str) -> Experiment {
        Experiment::from_str(Path::new("exp/seed.toml"), text).unwrap()
    }

    #[test]
    fn an_override_equals_the_same_edit_in_the_file() {
        let cases = [
            (
                vec![("backend.window", "7")],
                SEED.replacen("window = 20", "window = 7", 1),
            ),
            (
                vec![("sensor.noise_sigma", "0.02"), ("frontend.lm.max_iterations", "5")],
                SEED.replacen("noise_sigma = 0.05", "noise_sigma = 0.02", 1)
                    .replacen("max_iterations = 20", "max_iterations = 5", 1),
            ),
            (
                vec![("motion.control[2]", "0.2")],
                SEED.replacen("control = [0.6, 0.1, 0.1]", "control = [0.6, 0.1, 0.2]", 1),
            ),
            // A section the file does not have is created.
            (
                vec![("odometry.enabled", "true"), ("odometry.sigma", "[0.01, 0.01, 0.005]")],
                format!("{SEED}\n[odometry]\nenabled = true\nsigma = [0.01, 0.01, 0.005]\n"),
            ),
            (
                vec![("variants.define.w5.mode", "window_prior"), ("variants.define.w5.window", "5")],
                SEED.replacen(
                    "define.window_no_prior_anchored",
                    "define.w5 = { mode = \"window_prior\", window = 5 }\ndefine.window_no_prior_anchored",
                    1,
                ),
            ),
        ];
        for (sets, text) in cases {
            let a = with(&sets).unwrap();
            assert_eq!(a.resolved_toml(), file(&text).resolved_toml(), "{sets:?}");
            assert_ne!(a.resolved_toml(), file(SEED).resolved_toml(), "{sets:?}");
        }
    }

    #[test]
    fn one_lm_key_is_set_in_a_file_without_the_lm_table() {
        let table = "[backend.lm]\nmax_iterations = 20\nrelative_cost_tolerance = 1e-10\n\
                     step_tolerance = 1e-12\ninitial_damping = 1e-6\n\n";
        assert!(SEED.contains(table));
        let without = SEED.replacen(table, "", 1);
        let sets = [("backend.lm.max_iterations".to_string(), Value::Integer(1))];
        let set = Experiment::with_overrides(Path::new("exp/seed.toml"), &without, &sets).unwrap();
        let lm = &set.config.backend.lm;
        let default = LmConfig::default();
        assert_eq!(lm.max_iterations, 1);
        assert_eq!(lm.relative_cost_tolerance, default.relative_cost_tolerance);
        assert_eq!(lm.step_tolerance, default.step_tolerance);
        assert_eq!(lm.initial_damping, default.initial_damping);
        // The same as writing the one key in the file.
        let one_key = without.replacen(
            "[variants]",
            "[backend.lm]\nmax_iterations = 1\n\n[variants]",
            1,
        );
        assert_eq!(set.resolved_toml(), file(&one_key).resolved_toml());
    }

    #[test]
    fn an_unknown_key_is_refused_naming_it() {
        for key in ["backend.windwo", "lidar.range", "sensor.range.max"] {
            let msg = with(&[(key, "3")]).unwrap_err().to_string();
            assert!(msg.contains(&format!("`{key}`")), "{msg}");
            assert!(msg.contains("--set"), "{msg}");
        }
        let msg = with(&[("backend.windwo", "3")]).unwrap_err().to_string();
        assert!(msg.contains("unknown field `windwo`"), "{msg}");
        let msg = with(&[("motion.control[3]", "0.1")])
            .unwrap_err()
            .to_string();
        assert!(msg.contains("has 3 elements"), "{msg}");
        let msg = with(&[("backend..window", "3")]).unwrap_err().to_string();
        assert!(msg.contains("not a key"), "{msg}");
    }

    #[test]
    fn a_bad_value_is_refused_naming_the_key() {
        // Wrong type (deserialisation), out of range (validation), bad in combination.
        for (key, value, named, why) in [
            ("backend.window", "ten", "backend.window", "invalid type"),
            ("backend.window", "1", "backend.window", "at least 2"),
            (
                "sensor.noise_sigma",
                "-0.1",
                "sensor.noise_sigma",
                "greater than 0",
            ),
            (
                "sensor.range",
                "0.05",
                "sensor.min_range",
                "smaller than sensor.range",
            ),
        ] {
            let e = with(&[(key, value)]).unwrap_err();
            assert!(e.is_input());
            let msg = e.to_string();
            assert!(msg.contains(&format!("`{named}`")), "{msg}");
            assert!(msg.contains(why), "{msg}");
            assert!(msg.contains(&format!("{key}={value}")), "{msg}");
        }
    }

    #[test]
    fn the_files_own_mistakes_keep_their_position() {
        let text = SEED.replacen("[sensor]\n", "[sensor]\nfoV = 1.0\n", 1);
        let line = text.lines().position(|l| l == "foV = 1.0").unwrap() + 1;
        let sets = [("backend.window".to_string(), Value::Integer(10))];
        let msg = Experiment::with_overrides(Path::new("exp/seed.toml"), &text, &sets)
            .unwrap_err()
            .to_string();
        assert!(
            msg.starts_with(&format!("exp/seed.toml:{line}:1:")),
            "{msg}"
        );
    }

    #[test]
    fn values_split_at_top_level_commas_and_read_as_toml() {
        assert_eq!(split_values("5,10, 20"), ["5", "10", " 20"]);
        assert_eq!(
            split_values("[0.1, 0.2],[0.3, 0.4]"),
            ["[0.1, 0.2]", "[0.3, 0.4]"]
        );
        assert_eq!(split_values("\"a,b\",c"), ["\"a,b\"", "c"]);
        assert_eq!(parse_value("20"), Value::Integer(20));
        assert_eq!(parse_value(" 0.05 "), Value::Float(0.05));
        assert_eq!(parse_value("true"), Value::Boolean(true));
        assert_eq!(parse_value("random"), Value::String("random".into()));
        assert_eq!(parse_value("\"grid\""), Value::String("grid".into()));
        assert_eq!(
            parse_value("[1, 2]"),
            Value::Array(vec![Value::Integer(1), Value::Integer(2)])
        );
        assert_eq!(display_value(&parse_value("random")), "random");
        assert_eq!(display_value(&parse_value("[1, 2]")), "[1, 2]");
    }
}
