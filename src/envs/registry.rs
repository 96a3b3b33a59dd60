//! The registry: every id is `<Robot><Task><level>` built from the definitions, with
//! Safety-Gymnasium's names (`SafetyPointGoal1-v0`, `SafetyPointGoal1Gymnasium-v0`) as aliases.
//! Definitions are embedded; `Registry::with_dir` overlays a user's `robots/*.toml` and
//! `tasks/*.toml` (same name replaces, a new name adds ids).

use std::path::Path;
use std::sync::OnceLock;

use super::Env;
use super::defs::{EMBEDDED_LOCOMOTION, EMBEDDED_ROBOTS, EMBEDDED_TASKS, LocomotionDef, RobotDef, TaskDef};
use super::locomotion::{EnvOptions, LocomotionEnv};
use super::navigation::NavigationEnv;
use crate::error::{Error, Result};

#[derive(Clone, Debug)]
pub struct Registry {
    pub robots: Vec<RobotDef>,
    pub tasks: Vec<TaskDef>,
    pub locomotion: Vec<LocomotionDef>,
}

/// The registry of embedded definitions.
pub fn registry() -> &'static Registry {
    static REGISTRY: OnceLock<Registry> = OnceLock::new();
    REGISTRY.get_or_init(|| Registry::embedded().expect("embedded definitions are valid (checked by tests)"))
}

/// Makes an environment from the embedded registry.
pub fn make(id: &str) -> Result<Box<dyn Env>> {
    registry().make(id)
}

fn upsert<T>(list: &mut Vec<T>, item: T, name: impl Fn(&T) -> &str) {
    match list.iter().position(|x| name(x) == name(&item)) {
        Some(i) => list[i] = item,
        None => list.push(item),
    }
}

fn read_dir_tomls(dir: &Path) -> Result<Vec<(String, String)>> {
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let entries = std::fs::read_dir(dir).map_err(|e| Error::Io { path: dir.display().to_string(), source: e })?;
    let mut files: Vec<_> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|p| {
            let text =
                std::fs::read_to_string(&p).map_err(|e| Error::Io { path: p.display().to_string(), source: e })?;
            Ok((p.display().to_string(), text))
        })
        .collect()
}

impl Registry {
    pub fn embedded() -> Result<Self> {
        let robots = EMBEDDED_ROBOTS.iter().map(|(src, text)| RobotDef::parse(src, text)).collect::<Result<_>>()?;
        let tasks = EMBEDDED_TASKS.iter().map(|(src, text)| TaskDef::parse(src, text)).collect::<Result<_>>()?;
        let locomotion =
            EMBEDDED_LOCOMOTION.iter().map(|(src, text)| LocomotionDef::parse(src, text)).collect::<Result<_>>()?;
        Ok(Self { robots, tasks, locomotion })
    }

    /// The embedded definitions overlaid with `dir/robots/*.toml`, `dir/tasks/*.toml` and
    /// `dir/locomotion/*.toml`.
    pub fn with_dir(dir: &Path) -> Result<Self> {
        if !dir.is_dir() {
            return Err(Error::Invalid(format!(
                "definitions directory {} does not exist; expected a folder holding robots/*.toml and/or tasks/*.toml",
                dir.display()
            )));
        }
        let mut reg = Self::embedded()?;
        let robots = read_dir_tomls(&dir.join("robots"))?;
        let tasks = read_dir_tomls(&dir.join("tasks"))?;
        let locomotion = read_dir_tomls(&dir.join("locomotion"))?;
        if robots.is_empty() && tasks.is_empty() && locomotion.is_empty() {
            return Err(Error::Invalid(format!(
                "{} holds no robots/*.toml, tasks/*.toml or locomotion/*.toml files",
                dir.display()
            )));
        }
        for (src, text) in locomotion {
            upsert(&mut reg.locomotion, LocomotionDef::parse(&src, &text)?, |l| &l.name);
        }
        for (src, text) in robots {
            upsert(&mut reg.robots, RobotDef::parse(&src, &text)?, |r| &r.name);
        }
        for (src, text) in tasks {
            upsert(&mut reg.tasks, TaskDef::parse(&src, &text)?, |t| &t.name);
        }
        Ok(reg)
    }

    /// Every id, in a stable order (robot, task, level).
    pub fn ids(&self) -> Vec<String> {
        let mut ids = Vec::new();
        for r in &self.robots {
            for t in &self.tasks {
                for l in &t.levels {
                    ids.push(format!("{}{}{}", r.name, t.name, l.level));
                }
            }
        }
        ids.extend(self.locomotion.iter().map(|l| l.name.clone()));
        ids
    }

    /// Resolves an id or alias to (robot, task, level).
    fn resolve(&self, id: &str) -> Option<(&RobotDef, &TaskDef, u32)> {
        let core = match id.strip_prefix("Safety").and_then(|s| s.strip_suffix("-v0")) {
            Some(c) => c.strip_suffix("Gymnasium").unwrap_or(c),
            None => id,
        };
        for r in &self.robots {
            for t in &self.tasks {
                for l in &t.levels {
                    if core == format!("{}{}{}", r.name, t.name, l.level) {
                        return Some((r, t, l.level));
                    }
                }
            }
        }
        None
    }

    pub fn make(&self, id: &str) -> Result<Box<dyn Env>> {
        self.make_with(id, EnvOptions::default())
    }

    /// Makes an env with interface options (options that do not apply to it are ignored).
    pub fn make_with(&self, id: &str, options: EnvOptions) -> Result<Box<dyn Env>> {
        if let Some(def) = self.resolve_locomotion(id) {
            return Ok(Box::new(LocomotionEnv::new(def.clone(), options)?));
        }
        self.make_navigation(id).map(|e| Box::new(e) as Box<dyn Env>)
    }

    /// A locomotion env by id or by its Safety-Gymnasium alias `Safety<Name>Velocity-v1`.
    fn resolve_locomotion(&self, id: &str) -> Option<&LocomotionDef> {
        let core = id.strip_prefix("Safety").and_then(|s| s.strip_suffix("Velocity-v1")).unwrap_or(id);
        self.locomotion.iter().find(|l| l.name == core)
    }

    pub fn make_locomotion(&self, id: &str, options: EnvOptions) -> Result<LocomotionEnv> {
        match self.resolve_locomotion(id) {
            Some(def) => LocomotionEnv::new(def.clone(), options),
            None => Err(Error::UnknownEnv { id: id.to_string(), suggestions: self.nearest(id, 3) }),
        }
    }

    pub fn make_navigation(&self, id: &str) -> Result<NavigationEnv> {
        match self.resolve(id) {
            Some((r, t, level)) => NavigationEnv::new(r.clone(), t.clone(), level),
            None => Err(Error::UnknownEnv { id: id.to_string(), suggestions: self.nearest(id, 3) }),
        }
    }

    /// SHA-256 (hex) of the definitions behind `id`, as stored in datasets: a dataset made
    /// under other definitions says so.
    pub fn definition_hash(&self, id: &str) -> Result<String> {
        use sha2::Digest;
        let json = if let Some(def) = self.resolve_locomotion(id) {
            serde_json::to_string(def)
        } else {
            match self.resolve(id) {
                Some((r, t, level)) => serde_json::to_string(&(
                    r,
                    &t.name,
                    t.kind,
                    t.episode_steps,
                    &t.reward,
                    &t.lidar,
                    &t.goal,
                    t.level(level),
                )),
                None => return Err(Error::UnknownEnv { id: id.to_string(), suggestions: self.nearest(id, 3) }),
            }
        }
        .map_err(|e| Error::Invalid(format!("cannot hash the definitions of {id}: {e}")))?;
        Ok(hex(&sha2::Sha256::digest(json.as_bytes())))
    }

    /// The `n` ids closest to `id` by edit distance.
    pub fn nearest(&self, id: &str, n: usize) -> Vec<String> {
        let mut scored: Vec<(usize, String)> =
            self.ids().into_iter().map(|c| (edit_distance(&id.to_lowercase(), &c.to_lowercase()), c)).collect();
        scored.sort();
        scored.into_iter().take(n).map(|(_, c)| c).collect()
    }
}

/// Lower-case hexadecimal.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Levenshtein distance.
pub fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut prev = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let cur = row[j + 1];
            row[j + 1] = (prev + (ca != cb) as usize).min(row[j] + 1).min(cur + 1);
            prev = cur;
        }
    }
    row[b.len()]
}
