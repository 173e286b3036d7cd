//! Trajectory and graph interchange: TUM trajectories ([`tum`]) for evo, and g2o graphs
//! ([`g2o`]) for g2o, GTSAM and other solvers. Both read through [`crate::text`], so a
//! malformed line is reported with the file, the line and what was expected.

mod g2o;
mod tum;

pub use g2o::{load_g2o, parse_g2o, write_g2o};
pub use tum::{load_tum, parse_tum, quaternion_to_yaw, write_tum, yaw_to_quaternion};

use std::io;

fn non_finite(what: String) -> io::Error {
    io::Error::new(
        io::ErrorKind::InvalidInput,
        format!("{what} has a non-finite value and cannot be exported"),
    )
}

/// Shared by the formats' tests.
#[cfg(test)]
mod testing {
    use crate::text::TextError;
    use std::path::Path;

    pub fn path() -> &'static Path {
        Path::new("test.txt")
    }

    /// A deterministic pseudo-random number in [-1, 1) with a full mantissa.
    pub fn noise(k: usize) -> f64 {
        let v = ((k as f64) * 12.9898 + 78.233).sin() * 43758.5453;
        2.0 * (v - v.floor()) - 1.0
    }

    pub fn malformed_line(err: TextError) -> (usize, String) {
        match err {
            TextError::Malformed { line, message, .. } => (line, message),
            other => panic!("expected a malformed-line error, got {other}"),
        }
    }

    /// Every way of corrupting one line: truncation at each byte, and each token replaced.
    pub fn corruptions(text: &str) -> Vec<String> {
        const REPLACEMENTS: [&str; 12] = [
            "nan", "NaN", "inf", "-inf", "1e400", "-3", "1.5", "abc", "", "é", "\0", "1 2",
        ];
        let lines: Vec<&str> = text.lines().collect();
        let rebuild = |k: usize, replacement: &str| {
            let mut out = lines.clone();
            out[k] = replacement;
            out.join("\n")
        };
        let mut variants = Vec::new();
        for (k, line) in lines.iter().enumerate() {
            for (cut, _) in line.char_indices() {
                variants.push(rebuild(k, &line[..cut]));
            }
            let tokens: Vec<&str> = line.split_whitespace().collect();
            for t in 0..tokens.len() {
                for replacement in REPLACEMENTS {
                    let mut changed = tokens.clone();
                    changed[t] = replacement;
                    variants.push(rebuild(k, &changed.join(" ")));
                }
                let mut dropped = tokens.clone();
                dropped.remove(t);
                variants.push(rebuild(k, &dropped.join(" ")));
            }
        }
        // Cut the whole file at every byte as well.
        variants.extend(text.char_indices().map(|(cut, _)| text[..cut].to_string()));
        variants
    }
}
