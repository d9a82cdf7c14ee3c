//! The estimator config file (`strata estimator --config FILE`, or a deploy file's
//! `[estimator]` section). Every key but `id` is optional; the defaults are those of
//! [`EstimatorConfig::default`].
//!
//! ```toml
//! id = "door"                            # publishes on strata/{robot}/constraint/door
//! initial_direction = [-1.0, 0.0, 0.0]   # the guess before anything moved (robot base frame)
//! initial_confidence = 0.1
//! sample_step_m = 0.002                  # keep a point per 2 mm of motion (≥ 4σ of the noise)
//! window_m = 0.1                         # sliding window: 10 cm of path
//! min_travel_m = 0.005                   # net motion before the first estimate from motion
//! noise_m = 0.0001                       # position noise σ (circle vs line, fit quality)
//! min_radius_m = 0.05                    # radii accepted for a revolute estimate
//! max_radius_m = 3.0
//! confidence_travel_m = 0.02             # confidence grows as 1 − exp(−travel/0.02 m)
//! end_min_travel_m = 0.03                # end stops: no end before 3 cm of travel,
//! end_stall_m = 0.002                    # then standing still within 2 mm
//! end_stall_s = 0.5                      # for 0.5 s
//! end_pull_n = 1.0                       # under a pull along d of ≥ 1 N that did not fall
//! end_clear_m = 0.01                     # left when the handle moves on along d by 1 cm
//! ```

use crate::estimate::EstimatorConfig;
use nalgebra::Vector3;
use serde::Deserialize;
use toml::{Spanned, Value};

pub use strata_runtime::ConfigError;

/// A checked estimator config.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// The estimator id: the last chunk of strata/{robot}/constraint/{id}.
    pub id: String,
    /// The estimator's tuning (`initial_direction` still in the robot base frame).
    pub estimator: EstimatorConfig,
}

type V = Option<Spanned<Value>>;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Raw {
    id: V,
    initial_direction: V,
    initial_confidence: V,
    sample_step_m: V,
    window_m: V,
    min_travel_m: V,
    noise_m: V,
    min_radius_m: V,
    max_radius_m: V,
    confidence_travel_m: V,
    end_min_travel_m: V,
    end_stall_m: V,
    end_stall_s: V,
    end_pull_n: V,
    end_clear_m: V,
}

use strata_runtime::line_of;

use strata_runtime::toml_number as number;

impl Config {
    /// Parses and checks the text of `file` (named in errors).
    pub fn parse(file: &str, text: &str) -> Result<Config, ConfigError> {
        let err = |span: Option<std::ops::Range<usize>>, key: &str, message: String| ConfigError {
            file: file.into(),
            line: span.map(|s| line_of(text, s.start)),
            key: key.into(),
            message,
        };
        let raw: Raw = toml::from_str(text).map_err(|e| err(e.span(), "", e.message().trim().to_owned()))?;
        let id = match &raw.id {
            None => return Err(err(None, "id", "missing (required)".into())),
            Some(v) => match v.get_ref() {
                Value::String(s) => {
                    strata_bus::keys::check_id(s).map_err(|e| err(Some(v.span()), "id", e))?;
                    s.clone()
                }
                other => return Err(err(Some(v.span()), "id", format!("expected a string, found {other}"))),
            },
        };
        let mut cfg = EstimatorConfig::default();
        let mut spans = Vec::new();
        if let Some(v) = &raw.initial_direction {
            let items = match v.get_ref() {
                Value::Array(a) => a.iter().map(number).collect::<Option<Vec<f64>>>(),
                _ => None,
            };
            match items {
                Some(d) if d.len() == 3 => cfg.initial_direction = Vector3::new(d[0], d[1], d[2]),
                _ => return Err(err(Some(v.span()), "initial_direction", format!("expected 3 numbers, found {}", v.get_ref()))),
            }
            spans.push(("initial_direction", v.span()));
        }
        let fields: [(&'static str, &V, &mut f64); 13] = [
            ("initial_confidence", &raw.initial_confidence, &mut cfg.initial_confidence),
            ("sample_step_m", &raw.sample_step_m, &mut cfg.sample_step_m),
            ("window_m", &raw.window_m, &mut cfg.window_m),
            ("min_travel_m", &raw.min_travel_m, &mut cfg.min_travel_m),
            ("noise_m", &raw.noise_m, &mut cfg.noise_m),
            ("min_radius_m", &raw.min_radius_m, &mut cfg.min_radius_m),
            ("max_radius_m", &raw.max_radius_m, &mut cfg.max_radius_m),
            ("confidence_travel_m", &raw.confidence_travel_m, &mut cfg.confidence_travel_m),
            ("end_min_travel_m", &raw.end_min_travel_m, &mut cfg.end_min_travel_m),
            ("end_stall_m", &raw.end_stall_m, &mut cfg.end_stall_m),
            ("end_stall_s", &raw.end_stall_s, &mut cfg.end_stall_s),
            ("end_pull_n", &raw.end_pull_n, &mut cfg.end_pull_n),
            ("end_clear_m", &raw.end_clear_m, &mut cfg.end_clear_m),
        ];
        for (key, v, slot) in fields {
            if let Some(v) = v {
                match number(v.get_ref()) {
                    Some(x) => *slot = x,
                    None => return Err(err(Some(v.span()), key, format!("expected a number, found {}", v.get_ref()))),
                }
                spans.push((key, v.span()));
            }
        }
        cfg.check().map_err(|(key, message)| {
            let span = spans.iter().find(|(k, _)| *k == key).map(|(_, s)| s.clone());
            err(span, key, message)
        })?;
        Ok(Config { id, estimator: cfg })
    }

    /// Reads and parses `path`.
    pub fn read(path: &std::path::Path) -> Result<Config, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            file: file.clone(),
            line: None,
            key: String::new(),
            message: format!("cannot read: {e}"),
        })?;
        Config::parse(&file, &text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_defaults_and_overrides() {
        let c = Config::parse("e.toml", "id = \"door\"\n").unwrap();
        assert_eq!(c.id, "door");
        assert_eq!(c.estimator, EstimatorConfig::default());
        let c = Config::parse("e.toml", "id = \"d\"\ninitial_direction = [0, 1, 0]\nwindow_m = 0.2\n").unwrap();
        assert_eq!(c.estimator.initial_direction, Vector3::new(0.0, 1.0, 0.0));
        assert_eq!(c.estimator.window_m, 0.2);
    }

    #[test]
    fn errors_name_file_line_and_key() {
        let e = Config::parse("e.toml", "id = \"d\"\n\nwindow_m = -1\n").unwrap_err();
        assert_eq!(e.to_string(), "e.toml:3: window_m: -1 is not a positive length");
        let e = Config::parse("e.toml", "id = \"d\"\ninitial_direction = [0, 0]\n").unwrap_err();
        assert!(e.to_string().starts_with("e.toml:2: initial_direction: expected 3 numbers"), "{e}");
        let e = Config::parse("e.toml", "id = \"d\"\nbogus = 1\n").unwrap_err();
        assert!(e.to_string().starts_with("e.toml:2:") && e.to_string().contains("bogus"), "{e}");
        let e = Config::parse("e.toml", "window_m = 0.1\n").unwrap_err();
        assert_eq!(e.to_string(), "e.toml: id: missing (required)");
        let e = Config::parse("e.toml", "id = \"d\"\ninitial_direction = [0, 0, 0]\n").unwrap_err();
        assert!(e.to_string().starts_with("e.toml:2: initial_direction:"), "{e}");
    }
}
