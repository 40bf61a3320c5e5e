//! The service-set file: what runs, in which order, how readiness is seen and what happens
//! when a service dies or hangs. Loading checks everything it can before anything starts and
//! reports every problem at once (unknown key, bad value, duplicate id, unknown dependency,
//! cycle, missing binary), so `ldvnav up --check` gives the whole list in one go.
//!
//! Top level: `domain` (default `vehicle`), `delivery` (`live` | `lossless`), `log_dir`
//! (one `<id>.log` per service; relative to the file; `${domain}` in it is the set's domain,
//! so the same file run in two domains keeps two sets of files), `group_access` (`true`: the
//! owner's group may read and write the set's files too; default owner-only). Each `[[service]]`: `id`, `binary`
//! (a bare name is looked up next to the running program, then on PATH; with a `/`, relative
//! to the file), `args`, `env`, `depends_on`, `readiness` (`heartbeat` | `spawned`), `restart`
//! (`never` | `on-failure` | `always`), `max_restarts`, `backoff_ms`, `backoff_max_ms`,
//! `heartbeat_timeout_ms` (the liveness lease: a ready service silent this long is killed
//! as hung and restarted; doubled for its next process per hang in a row, up to 4×; 0: not
//! watched), `startup_deadline_ms`, `stop_grace_ms`, and the real-time keys the supervisor
//! applies to the process at spawn, inherited by its threads and children ([`RtOptions`]):
//! `cpu_affinity` (CPU indices), `sched_fifo_priority` (1–99), `timer_slack_ns`. Every
//! service also gets `LDVNAV_EPOCH_NS`, `LDVNAV_EPOCH_UNIX_NS` (the same instant as Unix time, the
//! recordings' time origin), `LDVNAV_DOMAIN` and `LDVNAV_SERVICE_ID`.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::time::Duration;

use ldvnav_bus::{Delivery, Domain};
use serde::Deserialize;
use thiserror::Error;

/// Placeholders substituted in `args` and `env` values when a service is started.
pub const PLACEHOLDERS: [&str; 3] = ["${domain}", "${id}", "${config_dir}"];

/// More services than this do not fit in one STATUS answer (catalogue::control).
pub const MAX_SERVICES: usize = ldvnav_bus::catalogue::control::MAX_RESPONSES;

/// Why a service-set file was refused: every problem found, each naming where it is.
#[derive(Debug, Error)]
#[error("{path}: {} problem(s):\n  - {}", .problems.len(), .problems.join("\n  - "))]
pub struct ConfigError {
    /// The file.
    pub path: String,
    /// One line per problem.
    pub problems: Vec<String>,
}

/// When a service counts as ready.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Readiness {
    /// A heartbeat with state READY from the started process (the ldvnav services' signal).
    #[default]
    Heartbeat,
    /// As soon as the process runs (for programs that publish no heartbeat).
    Spawned,
}

/// What to do when a service's process ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Never restart.
    Never,
    /// Restart after a non-zero exit, a signal, or a hang; a clean exit (0) stays stopped.
    #[default]
    OnFailure,
    /// Restart whatever the exit.
    Always,
}

/// One service as written in the file (durations in ms, as the keys say).
#[derive(Debug, Clone)]
struct RawService {
    id: String,
    binary: String,
    args: Vec<String>,
    env: BTreeMap<String, String>,
    depends_on: Vec<String>,
    readiness: Readiness,
    restart: RestartPolicy,
    max_restarts: u32,
    backoff_ms: u64,
    backoff_max_ms: u64,
    heartbeat_timeout_ms: u64,
    startup_deadline_ms: u64,
    stop_grace_ms: u64,
    cpu_affinity: Option<Vec<usize>>,
    sched_fifo_priority: Option<u32>,
    timer_slack_ns: Option<u64>,
}

/// Reads `key` of `t` as a `T`: one problem per bad value, naming the key, so one typo does
/// not hide the other problems of the same entry.
fn get<T: serde::de::DeserializeOwned>(
    t: &toml::Table,
    key: &str,
    default: T,
    where_: &str,
    problems: &mut Vec<String>,
) -> T {
    match t.get(key) {
        None => default,
        Some(v) => v.clone().try_into().unwrap_or_else(|e: toml::de::Error| {
            problems.push(format!("{where_}: `{key}`: {}", one_line(&e)));
            default
        }),
    }
}

fn raw_service(t: &toml::Table, where_: &str, problems: &mut Vec<String>) -> Option<RawService> {
    let mut required = |key: &str| match t.get(key) {
        Some(_) => Some(get(t, key, String::new(), where_, problems)),
        None => {
            problems.push(format!("{where_}: missing key `{key}`"));
            None
        }
    };
    let (id, binary) = (required("id"), required("binary"));
    let p = problems;
    let r = RawService {
        id: id?,
        binary: binary.unwrap_or_default(),
        args: get(t, "args", Vec::new(), where_, p),
        env: get(t, "env", BTreeMap::new(), where_, p),
        depends_on: get(t, "depends_on", Vec::new(), where_, p),
        readiness: get(t, "readiness", Readiness::default(), where_, p),
        restart: get(t, "restart", RestartPolicy::default(), where_, p),
        max_restarts: get(t, "max_restarts", default_max_restarts(), where_, p),
        backoff_ms: get(t, "backoff_ms", default_backoff_ms(), where_, p),
        backoff_max_ms: get(t, "backoff_max_ms", default_backoff_max_ms(), where_, p),
        heartbeat_timeout_ms: get(
            t,
            "heartbeat_timeout_ms",
            default_heartbeat_timeout_ms(),
            where_,
            p,
        ),
        startup_deadline_ms: get(
            t,
            "startup_deadline_ms",
            default_startup_deadline_ms(),
            where_,
            p,
        ),
        stop_grace_ms: get(t, "stop_grace_ms", default_stop_grace_ms(), where_, p),
        cpu_affinity: get(t, "cpu_affinity", None, where_, p),
        sched_fifo_priority: get(t, "sched_fifo_priority", None, where_, p),
        timer_slack_ns: get(t, "timer_slack_ns", None, where_, p),
    };
    Some(r)
}

const SERVICE_KEYS: [&str; 16] = [
    "id",
    "binary",
    "args",
    "env",
    "depends_on",
    "readiness",
    "restart",
    "max_restarts",
    "backoff_ms",
    "backoff_max_ms",
    "heartbeat_timeout_ms",
    "startup_deadline_ms",
    "stop_grace_ms",
    "cpu_affinity",
    "sched_fifo_priority",
    "timer_slack_ns",
];
const TOP_KEYS: [&str; 5] = ["domain", "delivery", "log_dir", "group_access", "service"];

fn default_max_restarts() -> u32 {
    10
}
// A kill -9'ed producer should be back within ~0.2 s (issue 7), so the first retry is quick;
// doubling up to 2 s keeps a service that crashes at once from spinning.
fn default_backoff_ms() -> u64 {
    50
}
fn default_backoff_max_ms() -> u64 {
    2000
}
// The liveness lease. Heartbeats come every 100 ms, but a lease of a few beats is what a
// loaded machine breaks: at load 6 on 2 cores a 500 ms lease declared a healthy producer hung
// four times in 3 s. Three seconds (thirty beats; ROS 2's bond defaults to 4 s) is far beyond
// scheduling delay and still stops a hung producer within seconds; a crash is seen at once,
// whatever the lease, from the child's exit.
fn default_heartbeat_timeout_ms() -> u64 {
    3000
}
fn default_startup_deadline_ms() -> u64 {
    10_000
}
fn default_stop_grace_ms() -> u64 {
    2000
}

/// One service of the set, checked, with durations converted.
#[derive(Debug, Clone, PartialEq)]
pub struct ServiceSpec {
    /// Unique id (also the heartbeat `service_id`).
    pub id: String,
    /// The binary as written.
    pub binary: String,
    /// Resolved path of the binary.
    pub program: PathBuf,
    /// Arguments (placeholders not yet substituted).
    pub args: Vec<String>,
    /// Extra environment.
    pub env: BTreeMap<String, String>,
    /// Ids this service needs ready before it starts.
    pub depends_on: Vec<String>,
    /// Readiness signal.
    pub readiness: Readiness,
    /// Restart policy.
    pub restart: RestartPolicy,
    /// Restarts allowed after failures before the service is given up.
    pub max_restarts: u32,
    /// First restart delay; doubles per consecutive failure.
    pub backoff: Duration,
    /// Longest restart delay.
    pub backoff_max: Duration,
    /// Silence after which a ready service counts as hung (0: not watched).
    pub heartbeat_timeout: Duration,
    /// Time from start to ready before the start counts as failed.
    pub startup_deadline: Duration,
    /// Time between SIGTERM and SIGKILL on stop.
    pub stop_grace: Duration,
    /// Scheduling the supervisor applies to the process at spawn.
    pub rt: RtOptions,
}

/// Real-time scheduling of one service, applied by the supervisor to the child between fork
/// and exec, so every thread and child the service starts inherits it. What the kernel refuses
/// (no CAP_SYS_NICE, a CPU the machine lacks) is reported, and the service runs without it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtOptions {
    /// `cpu_affinity`: the CPUs (indices as in /proc/cpuinfo) the service may run on.
    pub cpu_affinity: Option<Vec<usize>>,
    /// `sched_fifo_priority`: SCHED_FIFO at this priority (1–99) instead of SCHED_OTHER.
    pub sched_fifo_priority: Option<u8>,
    /// `timer_slack_ns`: the timer slack [ns] (the kernel's default is 50 µs).
    pub timer_slack_ns: Option<u64>,
}

impl RtOptions {
    /// No key set.
    pub fn is_empty(&self) -> bool {
        *self == Self::default()
    }
}

/// Highest CPU index `cpu_affinity` can name (the kernel's cpu_set_t holds this many).
pub const MAX_CPU_INDEX: usize = rustix::thread::CpuSet::MAX_CPU - 1;
/// Highest timer slack accepted [ns]: a second; more is a typo for a service that must wake on
/// time.
pub const MAX_TIMER_SLACK_NS: u64 = 1_000_000_000;

/// A checked service set.
#[derive(Debug, Clone)]
pub struct ServiceSet {
    /// Isolation domain.
    pub domain: Domain,
    /// Delivery policy of the set.
    pub delivery: Delivery,
    /// Directory for one `<id>.log` per service (None: children inherit stdout/stderr), as
    /// written relative to the file (may hold `${domain}`: [`ServiceSet::log_dir_in`]).
    pub log_dir: Option<PathBuf>,
    /// Share the set's files (shared memory, logs, recordings' directory) with the owner's
    /// group, for services that run as several users of one group; default owner-only.
    pub group_access: bool,
    /// Directory of the file (`${config_dir}`).
    pub config_dir: PathBuf,
    /// Services in file order.
    pub services: Vec<ServiceSpec>,
    /// Indices into `services` in start order (dependencies first).
    pub start_order: Vec<usize>,
}

impl ServiceSet {
    /// Loads and checks a file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            path: path.display().to_string(),
            problems: vec![format!("cannot read: {e}")],
        })?;
        let dir = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let dir = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
        Self::parse(&text, &dir).map_err(|problems| ConfigError {
            path: path.display().to_string(),
            problems,
        })
    }

    /// Parses and checks `text`; relative paths are relative to `config_dir`.
    pub fn parse(text: &str, config_dir: &Path) -> Result<Self, Vec<String>> {
        let mut problems = Vec::new();
        let table: toml::Table = toml::from_str(text).map_err(|e| vec![format!("{e}")])?;
        for k in table.keys() {
            if !TOP_KEYS.contains(&&**k) {
                problems.push(format!(
                    "unknown key `{k}` at top level (known: {})",
                    TOP_KEYS.join(", ")
                ));
            }
        }
        let top = "top level";
        let domain = match get::<Option<String>>(&table, "domain", None, top, &mut problems) {
            Some(d) => Domain::new(&d)
                .map_err(|e| problems.push(format!("domain: {:#}", anyhow::Error::from(e))))
                .ok(),
            None => Some(Domain {
                name: "vehicle".into(),
            }),
        };
        let delivery = get(&table, "delivery", Delivery::default(), top, &mut problems);
        let log_dir: Option<String> = get(&table, "log_dir", None, top, &mut problems);
        let group_access: bool = get(&table, "group_access", false, top, &mut problems);
        if let Some(p) = log_dir.as_deref().and_then(unknown_placeholder) {
            problems.push(format!(
                "log_dir: unknown placeholder `{p}` (known: ${{domain}}, ${{config_dir}})"
            ));
        } else if log_dir.as_deref().is_some_and(|d| d.contains("${id}")) {
            problems.push("log_dir: `${id}` means nothing here (one directory per set)".into());
        }
        let raw_services = table.get("service").cloned();

        let mut raws: Vec<RawService> = Vec::new();
        match raw_services {
            None => problems.push("no [[service]] entries".into()),
            Some(toml::Value::Array(items)) => {
                for (i, item) in items.into_iter().enumerate() {
                    let where_ = service_label(i, &item);
                    let toml::Value::Table(t) = item else {
                        problems.push(format!("{where_}: not a table"));
                        continue;
                    };
                    for k in t.keys() {
                        if !SERVICE_KEYS.contains(&&**k) {
                            problems.push(format!(
                                "{where_}: unknown key `{k}` (known: {})",
                                SERVICE_KEYS.join(", ")
                            ));
                        }
                    }
                    raws.extend(raw_service(&t, &where_, &mut problems));
                }
            }
            Some(_) => problems.push("`service` must be an array of tables ([[service]])".into()),
        }
        if raws.len() > MAX_SERVICES {
            problems.push(format!(
                "{} services: at most {MAX_SERVICES} fit in one status answer",
                raws.len()
            ));
        }

        let mut seen = HashMap::new();
        for (i, r) in raws.iter().enumerate() {
            if let Some(j) = seen.insert(r.id.as_str(), i) {
                problems.push(format!(
                    "service `{}`: duplicate id (entries {} and {})",
                    r.id,
                    j + 1,
                    i + 1
                ));
            }
        }
        let mut services = Vec::new();
        for r in &raws {
            check_service(r, &seen, config_dir, &mut problems);
            services.push(ServiceSpec {
                id: r.id.clone(),
                binary: r.binary.clone(),
                program: resolve_binary(&r.binary, config_dir).unwrap_or_default(),
                args: r.args.clone(),
                env: r.env.clone(),
                depends_on: r.depends_on.clone(),
                readiness: r.readiness,
                restart: r.restart,
                max_restarts: r.max_restarts,
                backoff: Duration::from_millis(r.backoff_ms),
                backoff_max: Duration::from_millis(r.backoff_max_ms),
                heartbeat_timeout: Duration::from_millis(r.heartbeat_timeout_ms),
                startup_deadline: Duration::from_millis(r.startup_deadline_ms),
                stop_grace: Duration::from_millis(r.stop_grace_ms),
                rt: RtOptions {
                    cpu_affinity: r.cpu_affinity.clone(),
                    sched_fifo_priority: r.sched_fifo_priority.map(|p| p.min(99) as u8),
                    timer_slack_ns: r.timer_slack_ns,
                },
            });
        }
        let start_order = match start_order(&services) {
            Ok(o) => o,
            Err(cycle) => {
                problems.push(format!("dependency cycle: {}", cycle.join(" -> ")));
                Vec::new()
            }
        };
        if !problems.is_empty() {
            return Err(problems);
        }
        let Some(domain) = domain else {
            return Err(vec!["domain: invalid".into()]);
        };
        Ok(Self {
            domain,
            delivery,
            log_dir: log_dir.map(|d| config_dir.join(d)),
            group_access,
            config_dir: config_dir.to_path_buf(),
            services,
            start_order,
        })
    }

    /// The log directory of the set run in `domain`: `${domain}` substituted, so two sets of
    /// one file in two domains never write the same files.
    pub fn log_dir_in(&self, domain: &Domain) -> Option<PathBuf> {
        let d = self.log_dir.as_ref()?.display().to_string();
        Some(PathBuf::from(substitute(
            &d,
            &domain.name,
            "",
            &self.config_dir,
        )))
    }

    /// The index of service `id`.
    pub fn index(&self, id: &str) -> Option<usize> {
        self.services.iter().position(|s| s.id == id)
    }
}

/// A service set built in memory (`ldvnav run --services`, the benchmark, the tests): written
/// out as the file it stands for and checked by [`ServiceSet::parse`], so it runs exactly as
/// that file would under `ldvnav up`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SetFile {
    /// `domain`.
    pub domain: String,
    /// `delivery`: `live` or `lossless`.
    pub delivery: String,
    /// `log_dir` (absolute; None: the services inherit this process's stdout and stderr).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub log_dir: Option<String>,
    /// The `[[service]]` entries, in file order.
    pub service: Vec<ServiceEntry>,
}

/// One `[[service]]` of a [`SetFile`]; a key left None takes the file's default.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ServiceEntry {
    /// `id`.
    pub id: String,
    /// `binary`.
    pub binary: String,
    /// `args`.
    pub args: Vec<String>,
    /// `depends_on`.
    pub depends_on: Vec<String>,
    /// `restart`: `never`, `on-failure` or `always`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub restart: Option<String>,
    /// `heartbeat_timeout_ms`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub heartbeat_timeout_ms: Option<u64>,
    /// `startup_deadline_ms`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub startup_deadline_ms: Option<u64>,
    /// `stop_grace_ms`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub stop_grace_ms: Option<u64>,
    /// `cpu_affinity` (CPU indices).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpu_affinity: Option<Vec<usize>>,
    /// `sched_fifo_priority` (1–99).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sched_fifo_priority: Option<u32>,
    /// `timer_slack_ns`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub timer_slack_ns: Option<u64>,
}

impl SetFile {
    /// The checked set (every problem named, as for a file); relative paths are taken from
    /// the working directory.
    pub fn to_set(&self) -> Result<ServiceSet, Vec<String>> {
        let text = toml::to_string(self).map_err(|e| vec![format!("writing the set: {e}")])?;
        ServiceSet::parse(&text, Path::new("."))
    }
}

/// `service[3] (id "x")` or `service[3]`: where a problem is, before its id is known good.
fn service_label(i: usize, item: &toml::Value) -> String {
    match item.get("id").and_then(|v| v.as_str()) {
        Some(id) => format!("service `{id}`"),
        None => format!("service entry {}", i + 1),
    }
}

/// toml's messages span lines with a source excerpt; one line reads better in a list.
fn one_line(e: &toml::de::Error) -> String {
    e.message().trim().replace('\n', " ")
}

fn check_service(
    r: &RawService,
    ids: &HashMap<&str, usize>,
    config_dir: &Path,
    problems: &mut Vec<String>,
) {
    let w = format!("service `{}`", r.id);
    let id_ok = !r.id.is_empty()
        && r.id.len() <= 32
        && r.id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if !id_ok {
        problems.push(format!(
            "{w}: id must be 1–32 characters of [A-Za-z0-9_-] (it is the heartbeat's service_id)"
        ));
    }
    for d in &r.depends_on {
        if d == &r.id {
            problems.push(format!("{w}: depends on itself"));
        } else if !ids.contains_key(d.as_str()) {
            problems.push(format!("{w}: unknown dependency `{d}`"));
        }
    }
    if resolve_binary(&r.binary, config_dir).is_none() {
        problems.push(format!(
            "{w}: binary `{}` not found or not executable (looked {})",
            r.binary,
            if r.binary.contains('/') {
                format!("at {}", config_dir.join(&r.binary).display())
            } else {
                "next to this program and on PATH".to_string()
            }
        ));
    }
    for s in r.args.iter().chain(r.env.values()) {
        if let Some(p) = unknown_placeholder(s) {
            problems.push(format!(
                "{w}: unknown placeholder `{p}` in `{s}` (known: {})",
                PLACEHOLDERS.join(", ")
            ));
        }
    }
    if r.backoff_max_ms < r.backoff_ms {
        problems.push(format!(
            "{w}: backoff_max_ms ({}) is below backoff_ms ({})",
            r.backoff_max_ms, r.backoff_ms
        ));
    }
    if r.startup_deadline_ms == 0 {
        problems.push(format!("{w}: startup_deadline_ms must be > 0"));
    }
    check_rt(r, &w, problems);
    if r.readiness == Readiness::Heartbeat && r.heartbeat_timeout_ms == 0 {
        problems.push(format!(
            "{w}: readiness = \"heartbeat\" needs heartbeat_timeout_ms > 0"
        ));
    }
}

/// The real-time keys' ranges. A CPU index within cpu_set_t but beyond this machine is not a
/// problem of the file (it may be written for the vehicle's computer): the kernel refuses it
/// at spawn, and the refusal is reported.
fn check_rt(r: &RawService, w: &str, problems: &mut Vec<String>) {
    if let Some(cpus) = &r.cpu_affinity {
        if cpus.is_empty() {
            problems.push(format!(
                "{w}: `cpu_affinity` is empty (no CPU to run on); leave the key out for every CPU"
            ));
        }
        if let Some(c) = cpus.iter().find(|&&c| c > MAX_CPU_INDEX) {
            problems.push(format!(
                "{w}: `cpu_affinity`: CPU index {c} is beyond {MAX_CPU_INDEX}, the highest the kernel's CPU set holds"
            ));
        }
        let mut sorted = cpus.clone();
        sorted.sort_unstable();
        if let Some(d) = sorted.windows(2).find(|p| p[0] == p[1]) {
            problems.push(format!(
                "{w}: `cpu_affinity`: CPU index {} given twice",
                d[0]
            ));
        }
    }
    if let Some(p) = r.sched_fifo_priority
        && !(1..=99).contains(&p)
    {
        problems.push(format!(
            "{w}: `sched_fifo_priority` = {p} is outside 1–99 (SCHED_FIFO's priorities)"
        ));
    }
    match r.timer_slack_ns {
        // PR_SET_TIMERSLACK takes 0 as "back to the default", not as no slack.
        Some(0) => problems.push(format!(
            "{w}: `timer_slack_ns` = 0 would mean the kernel's default (50 µs), not none; \
             1 is the least"
        )),
        Some(n) if n > MAX_TIMER_SLACK_NS => problems.push(format!(
            "{w}: `timer_slack_ns` = {n} is above {MAX_TIMER_SLACK_NS} (1 s)"
        )),
        _ => {}
    }
}

fn unknown_placeholder(s: &str) -> Option<String> {
    let mut rest = s;
    while let Some(i) = rest.find("${") {
        let tail = &rest[i..];
        let end = tail.find('}').map(|e| e + 1).unwrap_or(tail.len());
        let p = &tail[..end];
        if !PLACEHOLDERS.contains(&p) {
            return Some(p.to_string());
        }
        rest = &tail[end..];
    }
    None
}

/// Substitutes the placeholders in `s`.
pub fn substitute(s: &str, domain: &str, id: &str, config_dir: &Path) -> String {
    s.replace("${domain}", domain)
        .replace("${id}", id)
        .replace("${config_dir}", &config_dir.display().to_string())
}

/// Finds a binary: with a `/`, relative to the config directory (or absolute); a bare name
/// next to the running program first (so `ldvnav up` from target/release starts the
/// services built with it), then on PATH.
pub fn resolve_binary(binary: &str, config_dir: &Path) -> Option<PathBuf> {
    use std::os::unix::fs::PermissionsExt;
    let executable = |p: &Path| {
        std::fs::metadata(p)
            .map(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
            .unwrap_or(false)
    };
    if binary.is_empty() {
        return None;
    }
    if binary.contains('/') {
        let p = config_dir.join(binary);
        return executable(&p).then_some(p);
    }
    let here = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(|d| d.join(binary)));
    let path = std::env::var_os("PATH").unwrap_or_default();
    here.into_iter()
        .chain(std::env::split_paths(&path).map(|d| d.join(binary)))
        .find(|p| executable(p))
}

/// Start order (Kahn's algorithm, ties in file order); on a cycle, the ids along it.
fn start_order(services: &[ServiceSpec]) -> Result<Vec<usize>, Vec<String>> {
    let idx: HashMap<&str, usize> = services
        .iter()
        .enumerate()
        .map(|(i, s)| (s.id.as_str(), i))
        .collect();
    let deps: Vec<Vec<usize>> = services
        .iter()
        .map(|s| {
            s.depends_on
                .iter()
                .filter_map(|d| idx.get(d.as_str()).copied())
                .filter(|&j| services[j].id != s.id)
                .collect()
        })
        .collect();
    let mut placed = vec![false; services.len()];
    let mut order = Vec::new();
    while order.len() < services.len() {
        let next = (0..services.len()).find(|&i| !placed[i] && deps[i].iter().all(|&d| placed[d]));
        match next {
            Some(i) => {
                placed[i] = true;
                order.push(i);
            }
            None => return Err(find_cycle(&deps, &placed, services)),
        }
    }
    Ok(order)
}

/// Walks unplaced dependencies from an unplaced service until one repeats: that loop is a
/// cycle (every unplaced service has an unplaced dependency, so the walk never stops early).
fn find_cycle(deps: &[Vec<usize>], placed: &[bool], services: &[ServiceSpec]) -> Vec<String> {
    let Some(mut at) = (0..deps.len()).find(|&i| !placed[i]) else {
        return Vec::new();
    };
    let mut path = Vec::new();
    loop {
        if let Some(p) = path.iter().position(|&x| x == at) {
            let mut cycle: Vec<String> = path[p..]
                .iter()
                .map(|&i: &usize| services[i].id.clone())
                .collect();
            cycle.push(services[at].id.clone());
            return cycle;
        }
        path.push(at);
        match deps[at].iter().find(|&&d| !placed[d]) {
            Some(&d) => at = d,
            None => return path.iter().map(|&i| services[i].id.clone()).collect(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<ServiceSet, Vec<String>> {
        ServiceSet::parse(text, Path::new("/"))
    }

    #[test]
    fn orders_dependencies_first() {
        let s = parse(
            r#"
            [[service]]
            id = "nav"
            binary = "/bin/true"
            depends_on = ["align", "imu"]
            [[service]]
            id = "align"
            binary = "/bin/true"
            depends_on = ["imu"]
            [[service]]
            id = "imu"
            binary = "/bin/true"
            "#,
        )
        .unwrap();
        let ids: Vec<&str> = s
            .start_order
            .iter()
            .map(|&i| s.services[i].id.as_str())
            .collect();
        assert_eq!(ids, ["imu", "align", "nav"]);
        assert_eq!(s.services[0].backoff, Duration::from_millis(50));
        assert_eq!(s.domain.name, "vehicle");
    }

    #[test]
    fn names_every_problem() {
        let e = parse(
            r#"
            domian = "x"
            [[service]]
            id = "a"
            binary = "/no/such/binary"
            depends_on = ["b", "ghost"]
            restart = "sometimes"
            [[service]]
            id = "b"
            binary = "/bin/true"
            depends_on = ["a"]
            heartbeat_timout_ms = 5
            args = ["${nope}"]
            "#,
        )
        .unwrap_err();
        let all = e.join("\n");
        for needle in [
            "unknown key `domian`",
            "unknown key `heartbeat_timout_ms`",
            "unknown dependency `ghost`",
            "`/no/such/binary` not found",
            "sometimes",
            "unknown placeholder `${nope}`",
            "dependency cycle: a -> b -> a",
        ] {
            assert!(all.contains(needle), "missing {needle:?} in:\n{all}");
        }
        assert!(
            all.contains("`restart`: unknown variant `sometimes`"),
            "{all}"
        );
        assert!(!all.contains("unknown dependency `a`"), "{all}");
        let e = parse(
            r#"
            [[service]]
            id = "a"
            binary = "/bin/true"
            depends_on = ["c"]
            [[service]]
            id = "b"
            binary = "/bin/true"
            depends_on = ["a"]
            [[service]]
            id = "c"
            binary = "/bin/true"
            depends_on = ["b"]
            "#,
        )
        .unwrap_err();
        assert_eq!(e, ["dependency cycle: a -> c -> b -> a"]);
    }

    #[test]
    fn rejects_duplicates_and_bad_ids() {
        let e = parse(
            r#"
            [[service]]
            id = "a"
            binary = "/bin/true"
            [[service]]
            id = "a"
            binary = "/bin/true"
            [[service]]
            id = "with space"
            binary = "/bin/true"
            "#,
        )
        .unwrap_err();
        let all = e.join("\n");
        assert!(all.contains("`a`: duplicate id"), "{all}");
        assert!(all.contains("`with space`: id must be"), "{all}");
    }

    #[test]
    fn carries_the_real_time_keys() {
        let s = parse(
            r#"
            [[service]]
            id = "nav"
            binary = "/bin/true"
            cpu_affinity = [1, 0]
            sched_fifo_priority = 99
            timer_slack_ns = 1
            [[service]]
            id = "plain"
            binary = "/bin/true"
            "#,
        )
        .unwrap();
        assert_eq!(
            s.services[0].rt,
            RtOptions {
                cpu_affinity: Some(vec![1, 0]),
                sched_fifo_priority: Some(99),
                timer_slack_ns: Some(1),
            }
        );
        assert!(s.services[1].rt.is_empty());
        // The in-memory set file writes the same keys and gets the same options back.
        let file = SetFile {
            domain: "d".into(),
            delivery: "live".into(),
            log_dir: None,
            service: vec![ServiceEntry {
                id: "nav".into(),
                binary: "/bin/true".into(),
                cpu_affinity: Some(vec![1, 0]),
                sched_fifo_priority: Some(99),
                timer_slack_ns: Some(1),
                ..ServiceEntry::default()
            }],
        };
        assert_eq!(file.to_set().unwrap().services[0].rt, s.services[0].rt);
    }

    #[test]
    fn refuses_bad_real_time_values_naming_key_and_service() {
        let e = parse(
            r#"
            [[service]]
            id = "a"
            binary = "/bin/true"
            cpu_affinity = []
            sched_fifo_priority = 0
            timer_slack_ns = 0
            [[service]]
            id = "b"
            binary = "/bin/true"
            cpu_affinity = [3, 3, 1024]
            sched_fifo_priority = 100
            timer_slack_ns = 1000000001
            [[service]]
            id = "c"
            binary = "/bin/true"
            cpu_affinity = [-1]
            sched_fifo_priority = "high"
            timer_slack_ns = 1.5
            "#,
        )
        .unwrap_err();
        let all = e.join("\n");
        for needle in [
            "service `a`: `cpu_affinity` is empty",
            "service `a`: `sched_fifo_priority` = 0 is outside 1–99",
            "service `a`: `timer_slack_ns` = 0 would mean the kernel's default",
            "service `b`: `cpu_affinity`: CPU index 1024 is beyond 1023",
            "service `b`: `cpu_affinity`: CPU index 3 given twice",
            "service `b`: `sched_fifo_priority` = 100 is outside 1–99",
            "service `b`: `timer_slack_ns` = 1000000001 is above",
            "service `c`: `cpu_affinity`:",
            "service `c`: `sched_fifo_priority`:",
            "service `c`: `timer_slack_ns`:",
        ] {
            assert!(all.contains(needle), "missing {needle:?} in:\n{all}");
        }
        // Nine keys wrong, ten problems (b's CPU list has two): none hides another.
        assert_eq!(e.len(), 10, "{all}");
    }

    #[test]
    fn substitutes_placeholders() {
        assert_eq!(
            substitute(
                "${config_dir}/s.toml:${domain}:${id}",
                "d",
                "x",
                Path::new("/c")
            ),
            "/c/s.toml:d:x"
        );
        assert_eq!(
            unknown_placeholder("a ${domain} ${x} b"),
            Some("${x}".into())
        );
        assert_eq!(unknown_placeholder("${id}"), None);
    }
}
