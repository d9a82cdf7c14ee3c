//! The task config file: one subtask written the way the paper's tables write it.
//!
//! ```toml
//! id = "circle"            # the task id: its key strata/{robot}/tasks/{id}
//! priority = 2             # 1 = highest
//! type = "pose"            # "pose" | "joint_position" | "wrench" | "joint_torque"
//! frame = "lwr_tool_link"  # pose and wrench tasks; default the Model's tool link
//! gain = 10.0              # Λ: a number (λI), a list (diagonal) or a list of rows (full)
//! feedforward = false      # add Sᵀσ̇_d to λ
//! feedback = "model"       # wrench/torque tasks: "model" (identity 15), "model_damped"
//!                          # (without the IFC's damping torque D q̇) or "measured"
//!
//! [subspace]               # S; default the whole space
//! axes = [1, 2, 4, 5]      # 0-based columns of the identity ...
//! # basis = [[..m], ..]    # ... or S written out, one row per task-space direction
//! tool_frame = false       # rotational rows in tool coordinates (T_IE of Table IV)
//!
//! [desired]                # σ_d(t) = base + Σ terms
//! base = "initial"         # "initial" (σ_init), a list, or one number for every entry
//! in = "full"              # "full" (projected by Sᵀ) or "subspace"
//! terms = [{ circle = { axes = [1, 2], radius = 0.05, frequency_hz = 0.1 } }]
//! # other terms: { wiping = { axes, radii = [r1, r2], frequencies_hz = [f1, f2] } }
//! #              { ramp = { delta = [..], start_s, duration_s } }
//! ```
//!
//! A wrench task may instead take its σ_d from a constraint estimator (Table VI):
//! `from_constraint = { estimator = "door", magnitude = 10.0 }` gives σ_d = magnitude·d
//! in the force rows of the full wrench (moments 0), projected by Sᵀ; σ_d = 0 until the
//! first Constraint arrives. With `speed_m_per_s` the pull is governed instead
//! ([`crate::pull`]): `from_constraint = { estimator = "door", magnitude = 25.0,
//! speed_m_per_s = 0.03, holding_n = 2.0, rate_n_per_s = 10.0 }` opens at 3 cm/s with at
//! most 25 N, starting from and holding with at least 2 N, the pull changing by at most
//! 10 N/s (`holding_n` and `rate_n_per_s` have these defaults).
//!
//! Parsing has two steps: [`RawConfig::parse`] needs only the text (syntax, types, names),
//! [`RawConfig::resolve`] needs the robot model (frame names, dimensions, and
//! [`TaskSpec::check`]). Every error names the file, the line and the key.

use crate::pull::PullSettings;
use nalgebra::{DMatrix, DVector};
use serde::Deserialize;
use std::ops::Range;
use strata_core::{Base, DesiredIn, Feedback, Gain, RobotModel, Subspace, TaskKind, TaskSpec, Term, Trajectory};
use toml::{Spanned, Value};

pub use strata_runtime::ConfigError;

/// Where σ_d of a wrench task comes from when an estimator supplies it.
#[derive(Debug, Clone, PartialEq)]
pub struct FromConstraint {
    /// The estimator id: the task listens on strata/{robot}/constraint/{estimator}.
    pub estimator: String,
    /// σ_d = magnitude · d (N): the constant pull of Table VI, or, governed, the largest.
    pub magnitude: f64,
    /// With `speed_m_per_s`: the pull is governed to open at that speed
    /// ([`crate::pull::PullGovernor`]); without, it is the constant `magnitude`.
    pub pull: Option<PullSettings>,
}

/// Default `holding_n` of a governed pull (N).
pub const DEFAULT_HOLDING_N: f64 = 2.0;
/// Default `rate_n_per_s` of a governed pull (N/s).
pub const DEFAULT_RATE_N_PER_S: f64 = 10.0;

impl FromConstraint {
    /// The full-space σ_d [f·d; 0, 0, 0] for a direction d and a pull f (N).
    pub fn desired(&self, direction: [f64; 3], pull: f64) -> DVector<f64> {
        DVector::from_column_slice(&[pull * direction[0], pull * direction[1], pull * direction[2], 0.0, 0.0, 0.0])
    }
}

/// A subtask ready to run.
#[derive(Debug, Clone, PartialEq)]
pub struct TaskConfig {
    /// Its id.
    pub id: String,
    /// Type, S, Λ, σ_d, priority.
    pub spec: TaskSpec,
    /// σ_d from an estimator, for wrench tasks.
    pub from_constraint: Option<FromConstraint>,
}

type V = Option<Spanned<Value>>;

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
struct RawFile {
    id: V,
    priority: V,
    #[serde(rename = "type")]
    kind: V,
    frame: V,
    subspace: Option<Spanned<RawSubspace>>,
    gain: V,
    desired: Option<Spanned<RawDesired>>,
    feedforward: V,
    feedback: V,
    from_constraint: Option<Spanned<RawFromConstraint>>,
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
struct RawSubspace {
    axes: V,
    basis: V,
    tool_frame: V,
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
struct RawDesired {
    base: V,
    terms: V,
    #[serde(rename = "in")]
    within: V,
}

#[derive(Deserialize, Debug, Clone)]
#[serde(deny_unknown_fields)]
struct RawFromConstraint {
    estimator: V,
    magnitude: V,
    speed_m_per_s: V,
    holding_n: V,
    rate_n_per_s: V,
}

/// The task types of Table I.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Pose,
    JointPosition,
    Wrench,
    JointTorque,
}

/// A parsed file that has not yet met the robot model.
#[derive(Debug, Clone)]
pub struct RawConfig {
    file: String,
    text: String,
    raw: RawFile,
    kind: (Kind, Range<usize>),
    /// The id from the file (before any `--id` override).
    pub id: String,
    /// The priority from the file.
    pub priority: u32,
}

use strata_runtime::line_of;

use strata_runtime::toml_number as number;

fn type_name(v: &Value) -> &'static str {
    match v {
        Value::String(_) => "a string",
        Value::Integer(_) => "an integer",
        Value::Float(_) => "a number",
        Value::Boolean(_) => "a boolean",
        Value::Datetime(_) => "a date",
        Value::Array(_) => "a list",
        Value::Table(_) => "a table",
    }
}

impl RawConfig {
    /// The governed pull of `from_constraint`, if `speed_m_per_s` asks for it.
    fn pull_settings(&self, fc: &RawFromConstraint, magnitude: f64) -> Result<Option<PullSettings>, ConfigError> {
        let value = |v: &V, key: &str| -> Result<Option<(f64, Range<usize>)>, ConfigError> {
            match v {
                None => Ok(None),
                Some(v) => match number(v.get_ref()) {
                    Some(x) if x.is_finite() => Ok(Some((x, v.span()))),
                    _ => Err(self.error(Some(v.span()), &format!("from_constraint.{key}"), format!("{} is not a finite number", show(v.get_ref())))),
                },
            }
        };
        let speed = value(&fc.speed_m_per_s, "speed_m_per_s")?;
        let holding = value(&fc.holding_n, "holding_n")?;
        let rate = value(&fc.rate_n_per_s, "rate_n_per_s")?;
        let Some((speed, speed_span)) = speed else {
            if let Some((key, span)) = [("holding_n", &holding), ("rate_n_per_s", &rate)]
                .iter()
                .find_map(|(k, v)| v.as_ref().map(|(_, s)| (*k, s.clone())))
            {
                return Err(self.error(Some(span), &format!("from_constraint.{key}"), "only with speed_m_per_s (a governed pull)"));
            }
            return Ok(None);
        };
        if speed <= 0.0 {
            return Err(self.error(Some(speed_span), "from_constraint.speed_m_per_s", format!("{speed} is not a positive speed (m/s)")));
        }
        let (holding_n, holding_span) = holding.unwrap_or((DEFAULT_HOLDING_N, speed_span.clone()));
        if !(0.0..magnitude).contains(&holding_n) {
            return Err(self.error(Some(holding_span), "from_constraint.holding_n", format!("{holding_n} N is not in [0, magnitude = {magnitude} N)")));
        }
        let (rate_n_per_s, rate_span) = rate.unwrap_or((DEFAULT_RATE_N_PER_S, speed_span));
        if rate_n_per_s <= 0.0 {
            return Err(self.error(Some(rate_span), "from_constraint.rate_n_per_s", format!("{rate_n_per_s} is not a positive rate (N/s)")));
        }
        Ok(Some(PullSettings { max_n: magnitude, speed_m_per_s: speed, holding_n, rate_n_per_s }))
    }

    fn error(&self, span: Option<Range<usize>>, key: &str, message: impl Into<String>) -> ConfigError {
        ConfigError { file: self.file.clone(), line: span.map(|s| line_of(&self.text, s.start)), key: key.into(), message: message.into() }
    }

    /// Parses the text of `file` (named in errors): syntax, keys, types and names.
    pub fn parse(file: &str, text: &str) -> Result<RawConfig, ConfigError> {
        let raw: RawFile = toml::from_str(text).map_err(|e| {
            let message = e.message().trim().to_owned();
            // serde's messages for unknown fields name the key; keep toml's wording.
            ConfigError { file: file.into(), line: e.span().map(|s| line_of(text, s.start)), key: String::new(), message }
        })?;
        let mut config = RawConfig { file: file.into(), text: text.into(), raw: raw.clone(), kind: (Kind::Pose, 0..0), id: String::new(), priority: 0 };
        let missing = |config: &RawConfig, key: &str| config.error(None, key, "missing (required)");
        // id
        let id = raw.id.as_ref().ok_or_else(|| missing(&config, "id"))?;
        config.id = match id.get_ref() {
            Value::String(s) => {
                strata_bus::keys::check_id(s).map_err(|e| config.error(Some(id.span()), "id", e))?;
                s.clone()
            }
            other => return Err(config.error(Some(id.span()), "id", format!("expected a string, found {}", type_name(other)))),
        };
        // priority
        let p = raw.priority.as_ref().ok_or_else(|| missing(&config, "priority"))?;
        config.priority = match p.get_ref() {
            Value::Integer(i) if *i >= 1 && *i <= u32::MAX as i64 => *i as u32,
            Value::Integer(i) => return Err(config.error(Some(p.span()), "priority", format!("{i} is not a priority (1 is the highest)"))),
            other => return Err(config.error(Some(p.span()), "priority", format!("expected an integer ≥ 1, found {}", type_name(other)))),
        };
        // type
        let t = raw.kind.as_ref().ok_or_else(|| missing(&config, "type"))?;
        let kind = match t.get_ref() {
            Value::String(s) => match s.as_str() {
                "pose" => Kind::Pose,
                "joint_position" => Kind::JointPosition,
                "wrench" => Kind::Wrench,
                "joint_torque" => Kind::JointTorque,
                other => {
                    return Err(config.error(
                        Some(t.span()),
                        "type",
                        format!("unknown task type '{other}' (expected \"pose\", \"joint_position\", \"wrench\" or \"joint_torque\")"),
                    ))
                }
            },
            other => return Err(config.error(Some(t.span()), "type", format!("expected a string, found {}", type_name(other)))),
        };
        config.kind = (kind, t.span());
        if let Some(f) = &raw.frame {
            if !matches!(kind, Kind::Pose | Kind::Wrench) {
                return Err(config.error(Some(f.span()), "frame", "only pose and wrench tasks act on a frame"));
            }
            if !matches!(f.get_ref(), Value::String(_)) {
                return Err(config.error(Some(f.span()), "frame", format!("expected a link name, found {}", type_name(f.get_ref()))));
            }
        }
        if let Some(f) = &raw.feedback {
            if !matches!(kind, Kind::Wrench | Kind::JointTorque) {
                return Err(config.error(Some(f.span()), "feedback", "only wrench and joint_torque tasks have a feedback source"));
            }
        }
        if let Some(fc) = &raw.from_constraint {
            if kind != Kind::Wrench {
                return Err(config.error(Some(fc.span()), "from_constraint", "only a wrench task can take σ_d from a constraint"));
            }
            if raw.desired.is_some() {
                return Err(config.error(Some(fc.span()), "from_constraint", "give either desired or from_constraint, not both"));
            }
        } else if raw.desired.is_none() {
            return Err(missing(&config, "desired"));
        }
        Ok(config)
    }

    /// Builds the [`TaskSpec`] for `model` (`tool_link`: the frame used when the file
    /// names none), with the id replaced by `id` if given, and checks it.
    pub fn resolve(&self, model: &RobotModel, tool_link: Option<&str>, id: Option<&str>) -> Result<TaskConfig, ConfigError> {
        let raw = &self.raw;
        let n = model.dof();
        let (kind, _) = self.kind.clone();
        // frame
        let frame = match &raw.frame {
            Some(f) => {
                let Value::String(name) = f.get_ref() else { unreachable!("checked in parse") };
                model.frame_id(name).ok_or_else(|| {
                    self.error(Some(f.span()), "frame", format!("the robot has no link '{name}' on its chain (links: {})", frame_names(model)))
                })?
            }
            None => match tool_link {
                Some(name) => model
                    .frame_id(name)
                    .ok_or_else(|| self.error(None, "frame", format!("the robot's tool link '{name}' is not on its chain")))?,
                None => model.tip,
            },
        };
        // feedback
        let feedback = match &raw.feedback {
            None => Feedback::Model,
            Some(f) => match f.get_ref() {
                Value::String(s) if s == "model" => Feedback::Model,
                Value::String(s) if s == "model_damped" => Feedback::ModelDamped,
                Value::String(s) if s == "measured" => Feedback::Measured,
                other => {
                    return Err(self.error(Some(f.span()), "feedback", format!("expected \"model\", \"model_damped\" or \"measured\", found {}", show(other))))
                }
            },
        };
        let task_kind = match kind {
            Kind::Pose => TaskKind::Pose { frame },
            Kind::JointPosition => TaskKind::JointPosition,
            Kind::Wrench => TaskKind::Wrench { frame, feedback },
            Kind::JointTorque => TaskKind::JointTorque { feedback },
        };
        let dim = match kind {
            Kind::Pose | Kind::Wrench => 6,
            _ => n,
        };
        // subspace
        let subspace = match &raw.subspace {
            None => Subspace::full(dim),
            Some(s) => self.subspace(s, dim)?,
        };
        let m = subspace.rows();
        // gain
        let g = raw.gain.as_ref().ok_or_else(|| self.error(None, "gain", "missing (required)"))?;
        let gain = self.gain(g, m)?;
        // feedforward
        let feedforward = match &raw.feedforward {
            None => false,
            Some(f) => match f.get_ref() {
                Value::Boolean(b) => *b,
                other => return Err(self.error(Some(f.span()), "feedforward", format!("expected true or false, found {}", show(other)))),
            },
        };
        // desired
        let (desired, desired_in, from_constraint) = match (&raw.desired, &raw.from_constraint) {
            (_, Some(fc)) => {
                let fc_ref = fc.get_ref();
                let estimator = match &fc_ref.estimator {
                    Some(e) => match e.get_ref() {
                        Value::String(s) => {
                            strata_bus::keys::check_id(s).map_err(|err| self.error(Some(e.span()), "from_constraint.estimator", err))?;
                            s.clone()
                        }
                        other => {
                            return Err(self.error(Some(e.span()), "from_constraint.estimator", format!("expected an estimator id, found {}", show(other))))
                        }
                    },
                    None => return Err(self.error(Some(fc.span()), "from_constraint.estimator", "missing (required)")),
                };
                let magnitude = match &fc_ref.magnitude {
                    Some(v) => match number(v.get_ref()) {
                        Some(x) if x.is_finite() => x,
                        _ => return Err(self.error(Some(v.span()), "from_constraint.magnitude", format!("{} is not a finite number", show(v.get_ref())))),
                    },
                    None => return Err(self.error(Some(fc.span()), "from_constraint.magnitude", "missing (required)")),
                };
                let pull = self.pull_settings(fc_ref, magnitude)?;
                let from = FromConstraint { estimator, magnitude, pull };
                // Until the first Constraint: σ_d = 0 (no force).
                (Trajectory::constant(DVector::zeros(6)), DesiredIn::Full, Some(from))
            }
            (Some(d), None) => {
                let (traj, within) = self.desired(d, kind, dim, m)?;
                (traj, within, None)
            }
            (None, None) => unreachable!("checked in parse"),
        };
        let spec = TaskSpec { priority: self.priority, kind: task_kind, subspace, gain, desired, desired_in, feedforward };
        spec.check(model).map_err(|e| {
            let (key, span) = if e.starts_with("subspace") {
                ("subspace", raw.subspace.as_ref().map(|s| s.span()))
            } else if e.starts_with("gain") {
                ("gain", Some(g.span()))
            } else if e.starts_with("desired") {
                ("desired", raw.desired.as_ref().map(|s| s.span()))
            } else if e.starts_with("priority") {
                ("priority", raw.priority.as_ref().map(|s| s.span()))
            } else {
                ("", None)
            };
            let message = e.strip_prefix(&format!("{key}: ")).unwrap_or(&e).to_owned();
            self.error(span, key, message)
        })?;
        let id = id.map(str::to_owned).unwrap_or_else(|| self.id.clone());
        Ok(TaskConfig { id, spec, from_constraint })
    }

    fn subspace(&self, s: &Spanned<RawSubspace>, dim: usize) -> Result<Subspace, ConfigError> {
        let raw = s.get_ref();
        let mut subspace = match (&raw.axes, &raw.basis) {
            (Some(_), Some(b)) => return Err(self.error(Some(b.span()), "subspace.basis", "give either axes or basis, not both")),
            (None, None) => Subspace::full(dim),
            (Some(a), None) => {
                let Value::Array(items) = a.get_ref() else {
                    return Err(self.error(Some(a.span()), "subspace.axes", format!("expected a list of axis indices, found {}", show(a.get_ref()))));
                };
                let mut axes = Vec::new();
                for item in items {
                    match item {
                        Value::Integer(i) if *i >= 0 && (*i as usize) < dim => {
                            if axes.contains(&(*i as usize)) {
                                return Err(self.error(Some(a.span()), "subspace.axes", format!("axis {i} appears twice")));
                            }
                            axes.push(*i as usize)
                        }
                        Value::Integer(i) => {
                            return Err(self.error(Some(a.span()), "subspace.axes", format!("axis {i} is outside the task space (0-based, 0 to {})", dim - 1)))
                        }
                        other => return Err(self.error(Some(a.span()), "subspace.axes", format!("{} is not an axis index", show(other)))),
                    }
                }
                if axes.is_empty() {
                    return Err(self.error(Some(a.span()), "subspace.axes", "no axis given"));
                }
                Subspace::axes(dim, &axes)
            }
            (None, Some(b)) => {
                let rows = self.matrix(b, "subspace.basis")?;
                if rows.len() != dim {
                    return Err(self.error(Some(b.span()), "subspace.basis", format!("has {} rows, the task space {dim} (one row per direction)", rows.len())));
                }
                let cols = rows[0].len();
                Subspace { basis: DMatrix::from_fn(dim, cols, |r, c| rows[r][c]), tool_frame: false }
            }
        };
        if let Some(t) = &raw.tool_frame {
            match t.get_ref() {
                Value::Boolean(b) => subspace.tool_frame = *b,
                other => return Err(self.error(Some(t.span()), "subspace.tool_frame", format!("expected true or false, found {}", show(other)))),
            }
        }
        Ok(subspace)
    }

    /// A list of equally long lists of numbers.
    fn matrix(&self, v: &Spanned<Value>, key: &str) -> Result<Vec<Vec<f64>>, ConfigError> {
        let bad = |what: String| self.error(Some(v.span()), key, what);
        let Value::Array(rows) = v.get_ref() else { return Err(bad(format!("expected a list of rows, found {}", show(v.get_ref())))) };
        let mut out = Vec::new();
        for (r, row) in rows.iter().enumerate() {
            let Value::Array(items) = row else { return Err(bad(format!("row {r} is not a list"))) };
            let row: Vec<f64> = items
                .iter()
                .map(|x| {
                    number(x)
                        .filter(|x| x.is_finite())
                        .ok_or_else(|| bad(format!("row {r}: {} is not a finite number", show(x))))
                })
                .collect::<Result<_, _>>()?;
            if let Some(first) = out.first().map(|f: &Vec<f64>| f.len()) {
                if row.len() != first {
                    return Err(bad(format!("row {r} has {} entries, row 0 has {first}", row.len())));
                }
            }
            out.push(row);
        }
        if out.is_empty() || out[0].is_empty() {
            return Err(bad("is empty".into()));
        }
        Ok(out)
    }

    fn gain(&self, g: &Spanned<Value>, m: usize) -> Result<Gain, ConfigError> {
        let positive = |x: &Value| number(x).filter(|v| *v > 0.0 && v.is_finite());
        match g.get_ref() {
            v @ (Value::Integer(_) | Value::Float(_)) => match positive(v) {
                Some(k) => Ok(Gain::Scalar(k)),
                None => Err(self.error(Some(g.span()), "gain", format!("{} is not a positive number", show(v)))),
            },
            Value::Array(items) if items.iter().all(|i| !matches!(i, Value::Array(_))) => {
                let mut d = Vec::new();
                for (i, item) in items.iter().enumerate() {
                    match positive(item) {
                        Some(k) => d.push(k),
                        None => return Err(self.error(Some(g.span()), "gain", format!("entry {i}: {} is not a positive number", show(item)))),
                    }
                }
                if d.len() != m {
                    return Err(self.error(Some(g.span()), "gain", format!("has {} entries, the task {m} rows", d.len())));
                }
                Ok(Gain::Diagonal(DVector::from_vec(d)))
            }
            Value::Array(_) => {
                let rows = self.matrix(g, "gain")?;
                let (r, c) = (rows.len(), rows[0].len());
                if r != m || c != m {
                    return Err(self.error(Some(g.span()), "gain", format!("is {r}×{c}, the task needs {m}×{m}")));
                }
                Ok(Gain::Full(DMatrix::from_fn(m, m, |i, j| rows[i][j])))
            }
            other => Err(self.error(Some(g.span()), "gain", format!("expected a number, a list or a matrix, found {}", show(other)))),
        }
    }

    fn desired(&self, d: &Spanned<RawDesired>, kind: Kind, dim: usize, m: usize) -> Result<(Trajectory, DesiredIn), ConfigError> {
        let raw = d.get_ref();
        let within = match &raw.within {
            None => DesiredIn::Full,
            Some(w) => match w.get_ref() {
                Value::String(s) if s == "full" => DesiredIn::Full,
                Value::String(s) if s == "subspace" => DesiredIn::Subspace,
                other => return Err(self.error(Some(w.span()), "desired.in", format!("expected \"full\" or \"subspace\", found {}", show(other)))),
            },
        };
        if kind == Kind::Pose && within == DesiredIn::Subspace {
            let span = raw.within.as_ref().map(|w| w.span());
            return Err(self.error(span, "desired.in", "a pose task's σ_d is a full pose; write it in full coordinates"));
        }
        let size = match within {
            DesiredIn::Full => dim,
            DesiredIn::Subspace => m,
        };
        let base = match &raw.base {
            None => return Err(self.error(Some(d.span()), "desired.base", "missing (\"initial\", a list, or one number)")),
            Some(b) => match b.get_ref() {
                Value::String(s) if s == "initial" => Base::Initial,
                v @ (Value::Integer(_) | Value::Float(_)) => match number(v).filter(|x| x.is_finite()) {
                    Some(x) => Base::Constant(DVector::from_element(size, x)),
                    None => return Err(self.error(Some(b.span()), "desired.base", format!("{} is not a finite number", show(v)))),
                },
                Value::Array(items) => {
                    let values = self.numbers(items, b, "desired.base")?;
                    if values.len() != size {
                        let coords = if within == DesiredIn::Full { "the task space" } else { "the subspace" };
                        return Err(self.error(Some(b.span()), "desired.base", format!("has {} entries, {coords} {size}", values.len())));
                    }
                    Base::Constant(DVector::from_vec(values))
                }
                other => return Err(self.error(Some(b.span()), "desired.base", format!("expected \"initial\", a list or a number, found {}", show(other)))),
            },
        };
        let mut terms = Vec::new();
        if let Some(t) = &raw.terms {
            let Value::Array(items) = t.get_ref() else {
                return Err(self.error(Some(t.span()), "desired.terms", format!("expected a list of terms, found {}", show(t.get_ref()))));
            };
            for (i, item) in items.iter().enumerate() {
                terms.push(self.term(i, item, t, size)?);
            }
        }
        Ok((Trajectory { base, terms }, within))
    }

    fn numbers(&self, items: &[Value], at: &Spanned<Value>, key: &str) -> Result<Vec<f64>, ConfigError> {
        items
            .iter()
            .map(|x| {
                number(x)
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| self.error(Some(at.span()), key, format!("{} is not a finite number", show(x))))
            })
            .collect()
    }

    fn term(&self, i: usize, item: &Value, at: &Spanned<Value>, size: usize) -> Result<Term, ConfigError> {
        let key = format!("desired.terms[{i}]");
        let bad = |m: String| self.error(Some(at.span()), &key, m);
        let Value::Table(t) = item else {
            return Err(bad(format!("expected {{ circle = {{..}} }}, {{ wiping = {{..}} }} or {{ ramp = {{..}} }}, found {}", show(item))));
        };
        if t.len() != 1 {
            return Err(bad("a term is a table with exactly one of circle, wiping or ramp".into()));
        }
        let (name, body) = t.iter().next().expect("one entry");
        let Value::Table(body) = body else { return Err(bad(format!("{name}: expected a table of parameters"))) };
        let allowed: &[&str] = match name.as_str() {
            "circle" => &["axes", "radius", "frequency_hz"],
            "wiping" => &["axes", "radii", "frequencies_hz"],
            "ramp" => &["delta", "start_s", "duration_s"],
            other => return Err(bad(format!("unknown term '{other}' (expected circle, wiping or ramp)"))),
        };
        if let Some(k) = body.keys().find(|k| !allowed.contains(&k.as_str())) {
            return Err(bad(format!("{name}: unknown parameter '{k}' (expected {})", allowed.join(", "))));
        }
        let get = |k: &str| body.get(k).ok_or_else(|| bad(format!("{name}: missing {k}")));
        let scalar = |k: &str| -> Result<f64, ConfigError> {
            let v = get(k)?;
            number(v)
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(format!("{name}.{k}: {} is not a finite number", show(v))))
        };
        let list = |k: &str| -> Result<Vec<f64>, ConfigError> {
            let v = get(k)?;
            let Value::Array(items) = v else { return Err(bad(format!("{name}.{k}: expected a list, found {}", show(v)))) };
            items
                .iter()
                .map(|x| {
                    number(x)
                        .filter(|x| x.is_finite())
                        .ok_or_else(|| bad(format!("{name}.{k}: {} is not a finite number", show(x))))
                })
                .collect()
        };
        let pair = |k: &str| -> Result<[f64; 2], ConfigError> {
            let v = list(k)?;
            <[f64; 2]>::try_from(v.as_slice()).map_err(|_| bad(format!("{name}.{k}: expected 2 entries, found {}", v.len())))
        };
        let axes = || -> Result<[usize; 2], ConfigError> {
            let v = get("axes")?;
            let Value::Array(items) = v else { return Err(bad(format!("{name}.axes: expected two axis indices"))) };
            let ax: Vec<usize> = items
                .iter()
                .map(|x| match x {
                    Value::Integer(a) if *a >= 0 && (*a as usize) < size => Ok(*a as usize),
                    _ => Err(bad(format!("{name}.axes: {} is not an axis of the space of dimension {size} (0-based)", show(x)))),
                })
                .collect::<Result<_, _>>()?;
            <[usize; 2]>::try_from(ax.as_slice()).map_err(|_| bad(format!("{name}.axes: expected 2 axes, found {}", ax.len())))
        };
        Ok(match name.as_str() {
            "circle" => Term::Circle { axes: axes()?, radius: scalar("radius")?, frequency_hz: scalar("frequency_hz")? },
            "wiping" => Term::Wiping { axes: axes()?, radii: pair("radii")?, frequencies_hz: pair("frequencies_hz")? },
            _ => {
                let delta = list("delta")?;
                if delta.len() != size {
                    return Err(bad(format!("ramp.delta: has {} entries, the space {size}", delta.len())));
                }
                Term::Ramp {
                    delta: DVector::from_vec(delta),
                    start_s: if body.contains_key("start_s") { scalar("start_s")? } else { 0.0 },
                    duration_s: scalar("duration_s")?,
                }
            }
        })
    }
}

fn show(v: &Value) -> String {
    match v {
        Value::String(s) => format!("\"{s}\""),
        Value::Integer(_) | Value::Float(_) | Value::Boolean(_) => v.to_string(),
        other => type_name(other).to_owned(),
    }
}

fn frame_names(model: &RobotModel) -> String {
    model.frames.iter().map(|f| f.name.as_str()).collect::<Vec<_>>().join(", ")
}

/// Reads and parses `path` (syntax only; see [`RawConfig::resolve`]).
pub fn read(path: &std::path::Path) -> Result<RawConfig, ConfigError> {
    let file = path.display().to_string();
    let text =
        std::fs::read_to_string(path).map_err(|e| ConfigError { file: file.clone(), line: None, key: String::new(), message: format!("cannot read: {e}") })?;
    RawConfig::parse(&file, &text)
}
