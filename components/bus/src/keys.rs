//! The key expressions of the contract (docs/ARCHITECTURE.md §3) — the one place they are
//! spelled.

use std::fmt;

/// The role part of a liveliness key `strata/{robot}/alive/{role}/{id}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Role {
    /// The robot (or its simulator).
    Hardware,
    /// The combiner.
    Combiner,
    /// A subtask.
    Task,
    /// A constraint estimator.
    Estimator,
}

impl Role {
    /// The key chunk.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Hardware => "hardware",
            Role::Combiner => "combiner",
            Role::Task => "task",
            Role::Estimator => "estimator",
        }
    }

    fn parse(chunk: &str) -> Option<Role> {
        [Role::Hardware, Role::Combiner, Role::Task, Role::Estimator]
            .into_iter()
            .find(|r| r.as_str() == chunk)
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Why a name cannot be a key chunk.
pub fn check_id(id: &str) -> Result<(), String> {
    if id.is_empty() {
        return Err("an id must not be empty".into());
    }
    // Characters with a meaning in zenoh key expressions, and whitespace.
    if let Some(c) = id.chars().find(|c| matches!(c, '/' | '*' | '$' | '?' | '#' | '@') || c.is_whitespace()) {
        return Err(format!("id '{id}' contains '{c}', which key expressions reserve"));
    }
    Ok(())
}

/// The keys of one robot.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    root: String,
}

impl Keys {
    /// Keys under `strata/{robot}`.
    pub fn new(robot: &str) -> Self {
        Keys { root: format!("strata/{robot}") }
    }

    /// `strata/{robot}/state`: hardware → everyone, State.
    pub fn state(&self) -> String {
        format!("{}/state", self.root)
    }

    /// `strata/{robot}/command`: combiner → hardware, Command.
    pub fn command(&self) -> String {
        format!("{}/command", self.root)
    }

    /// `strata/{robot}/tasks/{task_id}`: each subtask → combiner, Contribution.
    pub fn task(&self, task_id: &str) -> String {
        format!("{}/tasks/{task_id}", self.root)
    }

    /// `strata/{robot}/tasks/*`: every subtask's contributions.
    pub fn all_tasks(&self) -> String {
        format!("{}/tasks/*", self.root)
    }

    /// `strata/{robot}/constraint/{estimator_id}`: estimator → tasks, Constraint.
    pub fn constraint(&self, estimator_id: &str) -> String {
        format!("{}/constraint/{estimator_id}", self.root)
    }

    /// `strata/{robot}/status`: combiner diagnostics, Status.
    pub fn status(&self) -> String {
        format!("{}/status", self.root)
    }

    /// `strata/{robot}/task_errors`: combiner → observers, TaskErrors (the tasks' error
    /// norms as combined, with every Status).
    pub fn task_errors(&self) -> String {
        format!("{}/task_errors", self.root)
    }

    /// `strata/{robot}/truth`: simulator ground truth, Truth.
    pub fn truth(&self) -> String {
        format!("{}/truth", self.root)
    }

    /// `strata/{robot}/model`: the hardware's queryable, Model.
    pub fn model(&self) -> String {
        format!("{}/model", self.root)
    }

    /// `strata/{robot}/alive/{role}/{id}`: liveliness token.
    pub fn alive(&self, role: Role, id: &str) -> String {
        format!("{}/alive/{}/{id}", self.root, role.as_str())
    }

    /// `strata/{robot}/**`: every key of this robot (the launcher's recording).
    pub fn all(&self) -> String {
        format!("{}/**", self.root)
    }

    /// `strata/{robot}/launch/{request}`: the launcher's control queryables
    /// (`add-task`, `remove-task`), served by `strata run` while a set runs.
    pub fn launch(&self, request: &str) -> String {
        format!("{}/launch/{request}", self.root)
    }

    /// `strata/{robot}/hardware/{request}`: the hardware's control queryables (`recover`:
    /// a real arm's recovery from a reflex), asked by an operator.
    pub fn hardware(&self, request: &str) -> String {
        format!("{}/hardware/{request}", self.root)
    }

    /// `strata/{robot}/alive`.
    pub fn alive_prefix(&self) -> String {
        format!("{}/alive", self.root)
    }

    /// The task id of a concrete `strata/{robot}/tasks/{id}` key.
    pub fn task_id_of<'k>(&self, key: &'k str) -> Option<&'k str> {
        key.strip_prefix(&self.root)?
            .strip_prefix("/tasks/")
            .filter(|id| !id.is_empty() && !id.contains('/'))
    }
}

/// Role and id of a concrete liveliness key under `prefix`.
pub fn parse_alive(prefix: &str, key: &str) -> Option<(Role, String)> {
    let rest = key.strip_prefix(prefix)?.strip_prefix('/')?;
    let (role, id) = rest.split_once('/')?;
    if id.is_empty() || id.contains('/') {
        return None;
    }
    Some((Role::parse(role)?, id.to_owned()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_spell_the_contract() {
        let k = Keys::new("lwr");
        assert_eq!(k.state(), "strata/lwr/state");
        assert_eq!(k.command(), "strata/lwr/command");
        assert_eq!(k.task("wrench_x"), "strata/lwr/tasks/wrench_x");
        assert_eq!(k.constraint("door"), "strata/lwr/constraint/door");
        assert_eq!(k.status(), "strata/lwr/status");
        assert_eq!(k.task_errors(), "strata/lwr/task_errors");
        assert_eq!(k.truth(), "strata/lwr/truth");
        assert_eq!(k.model(), "strata/lwr/model");
        assert_eq!(k.alive(Role::Task, "a"), "strata/lwr/alive/task/a");
        assert_eq!(Keys::new("arm2").state(), "strata/arm2/state");
    }

    #[test]
    fn concrete_keys_parse_back() {
        let k = Keys::new("lwr");
        assert_eq!(k.task_id_of("strata/lwr/tasks/circle"), Some("circle"));
        assert_eq!(k.task_id_of("strata/lwr/tasks/"), None);
        assert_eq!(k.task_id_of("strata/other/tasks/circle"), None);
        assert_eq!(parse_alive(&k.alive_prefix(), "strata/lwr/alive/combiner/main"), Some((Role::Combiner, "main".into())));
        assert_eq!(parse_alive(&k.alive_prefix(), "strata/lwr/alive/robot/x"), None);
        assert_eq!(parse_alive(&k.alive_prefix(), "strata/lwr/alive/task/a/b"), None);
    }

    #[test]
    fn ids_with_key_expression_syntax_are_refused() {
        assert!(check_id("wrench_x").is_ok());
        assert!(check_id("Türgriff-λ").is_ok());
        for bad in ["", "a/b", "a*", "$x", "a b", "q?"] {
            assert!(check_id(bad).is_err(), "{bad:?} accepted");
        }
    }
}
