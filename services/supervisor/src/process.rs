//! Child processes: spawn in their own process group with the service's real-time
//! scheduling, signal the group, describe exits.

use std::fs::OpenOptions;
use std::io::Read;
use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};

use crate::config::RtOptions;

/// What to start.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Launch {
    /// Resolved program.
    pub program: PathBuf,
    /// Arguments, placeholders substituted.
    pub args: Vec<String>,
    /// Environment added to the supervisor's.
    pub env: Vec<(String, String)>,
}

impl Launch {
    /// The command line, for messages and `ctl status`.
    pub fn command_line(&self) -> String {
        let mut s = self.program.display().to_string();
        for a in &self.args {
            s.push(' ');
            s.push_str(a);
        }
        s
    }
}

/// One real-time key's outcome in a started process.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RtOutcome {
    /// Not asked for.
    Unset,
    /// In effect.
    Applied,
    /// The kernel refused it with this errno; the process runs without it.
    Refused(i32),
    /// Accepted, but another value is in effect (timer slack: the kernel gives a SCHED_FIFO
    /// task none, whatever it asked for) [the key's unit].
    Superseded(u64),
}

/// What the kernel did with a service's [`RtOptions`] in one process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RtApplied {
    /// The options asked for.
    pub asked: RtOptions,
    /// `cpu_affinity`.
    pub cpu_affinity: RtOutcome,
    /// `sched_fifo_priority`.
    pub sched_fifo_priority: RtOutcome,
    /// `timer_slack_ns`.
    pub timer_slack_ns: RtOutcome,
}

impl RtApplied {
    /// (key, value as written, outcome) of every key asked for.
    pub fn keys(&self) -> Vec<(&'static str, String, RtOutcome)> {
        let a = &self.asked;
        let mut v = Vec::new();
        if let Some(c) = &a.cpu_affinity {
            let list: Vec<String> = c.iter().map(|c| c.to_string()).collect();
            v.push((
                "cpu_affinity",
                format!("[{}]", list.join(",")),
                self.cpu_affinity,
            ));
        }
        if let Some(p) = a.sched_fifo_priority {
            v.push((
                "sched_fifo_priority",
                p.to_string(),
                self.sched_fifo_priority,
            ));
        }
        if let Some(n) = a.timer_slack_ns {
            v.push(("timer_slack_ns", n.to_string(), self.timer_slack_ns));
        }
        v
    }

    /// The refused keys: (key, errno).
    pub fn refused(&self) -> Vec<(&'static str, i32)> {
        self.keys()
            .into_iter()
            .filter_map(|(k, _, o)| match o {
                RtOutcome::Refused(e) => Some((k, e)),
                _ => None,
            })
            .collect()
    }

    /// `cpu_affinity=[1] applied, sched_fifo_priority=10 refused (EPERM)`: the prefix of the
    /// service's `ctl status` message ([`RT_PREFIX`]); empty when no key is set.
    pub fn summary(&self) -> String {
        let parts: Vec<String> = self
            .keys()
            .into_iter()
            .map(|(k, v, o)| match o {
                RtOutcome::Refused(e) => format!("{k}={v} refused ({})", errno_name(e)),
                RtOutcome::Superseded(x) => format!("{k}={v} superseded ({x} in effect)"),
                _ => format!("{k}={v} applied"),
            })
            .collect();
        parts.join(", ")
    }
}

/// A status message that starts with this carries the service's real-time outcome
/// ([`RtApplied::summary`]) up to [`RT_SEPARATOR`], then the command line.
pub const RT_PREFIX: &str = "rt: ";
/// Ends the real-time outcome in a status message.
pub const RT_SEPARATOR: &str = " | ";

/// Splits a status message into the real-time outcome (if any) and the command line.
pub fn split_rt(message: &str) -> (Option<&str>, &str) {
    match message
        .strip_prefix(RT_PREFIX)
        .and_then(|m| m.split_once(RT_SEPARATOR))
    {
        Some((rt, cmd)) => (Some(rt), cmd),
        None => (None, message),
    }
}

/// `EPERM (1)`: the errno's symbolic name, as the man pages spell it.
pub fn errno_name(e: i32) -> String {
    let name = match e {
        libc::EPERM => "EPERM",
        libc::EINVAL => "EINVAL",
        libc::ESRCH => "ESRCH",
        libc::EFAULT => "EFAULT",
        libc::ENOSYS => "ENOSYS",
        libc::EACCES => "EACCES",
        _ => "errno",
    };
    format!("{name} ({e})")
}

/// Starts `launch` with the real-time options `rt`; output goes to `log` (appended) or is
/// inherited. A refused option does not fail the start: the outcome says what took effect.
pub fn spawn(
    launch: &Launch,
    log: Option<&Path>,
    rt: &RtOptions,
) -> std::io::Result<(Child, RtApplied)> {
    let mut cmd = Command::new(&launch.program);
    cmd.args(&launch.args)
        .envs(launch.env.iter().map(|(k, v)| (k, v)))
        .stdin(Stdio::null())
        // Own process group: Ctrl-C on the terminal reaches only the supervisor, which then
        // stops the set in reverse order instead of every process dying at once; and a stop
        // signal to the group also reaches anything the service started itself.
        .process_group(0);
    if let Some(path) = log {
        // Owner-only (or group, `group_access`): a service's log holds the vehicle's track and
        // the set's command lines. (The supervisor made the directory before starting anything.)
        let f = OpenOptions::new()
            .create(true)
            .append(true)
            .mode(ldvnav_bus::access_mode(0o600))
            .open(path)?;
        // The umask may have taken the group's bits off (and an older log keeps its mode).
        f.set_permissions(std::os::unix::fs::PermissionsExt::from_mode(
            ldvnav_bus::access_mode(0o600),
        ))?;
        cmd.stdout(f.try_clone()?).stderr(f);
    }
    // The child reports each option's errno through a pipe (it cannot return them): written
    // before exec, read once spawn has returned, i.e. after the exec.
    let (mut report_rx, report_tx) = std::io::pipe()?;
    let plan = RtPlan::new(rt);
    pre_exec_on_spawn(&mut cmd, plan, report_tx);
    let child = cmd.spawn();
    // The write end's parent copy goes with the closure, so a short report is an error, not
    // a wait.
    drop(cmd);
    let child = child?;
    let mut report = [0u8; REPORT_BYTES];
    let outcome = match report_rx.read_exact(&mut report) {
        Ok(()) => report,
        // No report (a child that passed pre_exec always writes one): every option asked for
        // counts as refused rather than claimed.
        Err(_) => {
            let mut r = [0u8; REPORT_BYTES];
            for k in 0..3 {
                r[4 * k..4 * k + 4].copy_from_slice(&libc::ENOSYS.to_ne_bytes());
            }
            r
        }
    };
    let slack_in_effect = u64::from_ne_bytes(outcome[12..20].try_into().unwrap_or_default());
    let field = |k: usize, asked: bool| {
        let e = i32::from_ne_bytes(outcome[4 * k..4 * k + 4].try_into().unwrap_or_default());
        match (asked, e) {
            (false, _) => RtOutcome::Unset,
            (true, 0) => RtOutcome::Applied,
            (true, e) => RtOutcome::Refused(e),
        }
    };
    let applied = RtApplied {
        asked: rt.clone(),
        cpu_affinity: field(0, rt.cpu_affinity.is_some()),
        sched_fifo_priority: field(1, rt.sched_fifo_priority.is_some()),
        timer_slack_ns: match field(2, rt.timer_slack_ns.is_some()) {
            RtOutcome::Applied if Some(slack_in_effect) != rt.timer_slack_ns => {
                RtOutcome::Superseded(slack_in_effect)
            }
            o => o,
        },
    };
    Ok((child, applied))
}

/// The child's report: the errno of affinity, policy and slack (i32 each, 0: applied), then
/// the timer slack in effect once all are set (u64) [ns].
const REPORT_BYTES: usize = 20;

/// The real-time options in the form the child applies without allocating.
struct RtPlan {
    cpus: Option<rustix::thread::CpuSet>,
    fifo_priority: Option<i32>,
    slack_ns: Option<std::num::NonZeroU64>,
}

impl RtPlan {
    fn new(rt: &RtOptions) -> Self {
        Self {
            cpus: rt.cpu_affinity.as_ref().map(|list| {
                let mut set = rustix::thread::CpuSet::new();
                // The parse checked every index against CpuSet::MAX_CPU.
                for &c in list
                    .iter()
                    .filter(|&&c| c < rustix::thread::CpuSet::MAX_CPU)
                {
                    set.set(c);
                }
                set
            }),
            fifo_priority: rt.sched_fifo_priority.map(i32::from),
            slack_ns: rt.timer_slack_ns.and_then(std::num::NonZeroU64::new),
        }
    }
}

/// Between fork and exec: the parent-death signal, then the real-time options, each one's
/// errno written to `report` (0: applied). If the supervisor dies (even by SIGKILL), its
/// services get SIGTERM rather than running on unsupervised and holding the streams.
/// Affinity, scheduling policy and timer slack all survive exec and are inherited by every
/// thread and child the service creates. `pre_exec` is the one `unsafe` left in the crate:
/// the standard library cannot check what the closure does between fork and exec.
#[allow(unsafe_code)]
fn pre_exec_on_spawn(cmd: &mut Command, plan: RtPlan, report: std::io::PipeWriter) {
    use rustix::process::{Pid, Signal, getppid, set_parent_process_death_signal};
    let errno = |r: rustix::io::Result<()>| r.err().map_or(0, |e| e.raw_os_error());
    // SAFETY: the closure runs in the child between fork and exec; it only makes system calls
    // (prctl, getppid, sched_setaffinity, sched_setscheduler, write) on values prepared before
    // the fork: no allocation, no locks, all async-signal-safe. `sched_setscheduler` gets a
    // valid pointer to a sched_param on the closure's stack.
    unsafe {
        cmd.pre_exec(move || {
            set_parent_process_death_signal(Some(Signal::TERM))?;
            // The parent died before the prctl: the death signal will never come.
            if getppid() == Some(Pid::INIT) {
                return Err(std::io::Error::other("supervisor exited during spawn"));
            }
            let affinity = plan
                .cpus
                .as_ref()
                .map_or(0, |s| errno(rustix::thread::sched_setaffinity(None, s)));
            let fifo = plan.fifo_priority.map_or(0, |p| {
                let param = libc::sched_param { sched_priority: p };
                if libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 {
                    0
                } else {
                    std::io::Error::last_os_error()
                        .raw_os_error()
                        .unwrap_or(libc::EINVAL)
                }
            });
            let slack = plan.slack_ns.map_or(0, |n| {
                errno(rustix::thread::set_current_timer_slack(Some(n)))
            });
            // Read back: the kernel keeps a SCHED_FIFO task's slack at 0 and ignores the prctl.
            let in_effect = rustix::thread::current_timer_slack().unwrap_or(0);
            let mut r = [0u8; REPORT_BYTES];
            r[0..4].copy_from_slice(&affinity.to_ne_bytes());
            r[4..8].copy_from_slice(&fifo.to_ne_bytes());
            r[8..12].copy_from_slice(&slack.to_ne_bytes());
            r[12..20].copy_from_slice(&in_effect.to_ne_bytes());
            // 20 bytes into an empty pipe: one write, never partial (below PIPE_BUF).
            let _ = rustix::io::write(&report, &r);
            Ok(())
        });
    }
}

/// Sends `sig` (a signal number, e.g. `libc::SIGTERM`) to the process group led by `pid`.
pub fn signal_group(pid: u32, sig: i32) {
    let (Some(group), Some(sig)) = (
        rustix::process::Pid::from_raw(pid as i32).filter(|p| p.as_raw_nonzero().get() > 1),
        rustix::process::Signal::from_named_raw(sig),
    ) else {
        return;
    };
    // A group that is already gone yields ESRCH: nothing to do.
    let _ = rustix::process::kill_process_group(group, sig);
}

/// "exit code 1", "killed by signal 9 (SIGKILL)".
pub fn describe(status: ExitStatus) -> String {
    if let Some(c) = status.code() {
        return format!("exit code {c}");
    }
    match status.signal() {
        Some(s) => format!("killed by signal {s} ({})", signal_name(s)),
        None => "ended".into(),
    }
}

fn signal_name(s: i32) -> &'static str {
    match s {
        libc::SIGKILL => "SIGKILL",
        libc::SIGTERM => "SIGTERM",
        libc::SIGINT => "SIGINT",
        libc::SIGABRT => "SIGABRT",
        libc::SIGSEGV => "SIGSEGV",
        libc::SIGBUS => "SIGBUS",
        libc::SIGPIPE => "SIGPIPE",
        _ => "signal",
    }
}
