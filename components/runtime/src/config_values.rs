//! Values every component's config file shares: a bound per joint or for all of them, a
//! count of ticks, and a toml error placed at its line and key.

use crate::{key_at, line_of, ConfigError};
use serde::Deserialize;

/// A whole number ≥ 0 (a count of ticks); the error says so whatever the integer type.
pub fn count<'de, D: serde::Deserializer<'de>, T: TryFrom<i64>>(d: D) -> Result<T, D::Error> {
    struct Count;
    impl serde::de::Visitor<'_> for Count {
        type Value = i64;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a whole number ≥ 0")
        }
        fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<i64, E> {
            Ok(v)
        }
    }
    let v = d.deserialize_i64(Count)?;
    T::try_from(v).map_err(|_| serde::de::Error::custom(format!("expected a whole number ≥ 0, found {v}")))
}

/// A bound given for every joint at once or joint by joint.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum PerJoint {
    /// The same value for every joint.
    All(f64),
    /// One value per joint, in chain order.
    Each(Vec<f64>),
}

impl PerJoint {
    /// The value of each of `n` joints; `None` when a list has the wrong length.
    pub fn per_joint(&self, n: usize) -> Option<Vec<f64>> {
        match self {
            PerJoint::All(v) => Some(vec![*v; n]),
            PerJoint::Each(v) => (v.len() == n).then(|| v.clone()),
        }
    }
}

/// A toml error as a [`ConfigError`] of no file: its line and the key it points at.
pub fn toml_error(text: &str, e: &toml::de::Error) -> ConfigError {
    let at = e.span().map(|s| s.start);
    ConfigError {
        file: String::new(),
        line: at.map(|a| line_of(text, a)),
        key: at.and_then(|a| key_at(text, a)).unwrap_or_default(),
        message: e.message().trim().to_owned(),
    }
}
