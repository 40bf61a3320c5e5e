//! Child processes: spawn in their own process group, signal the group, describe exits.

use std::fs::OpenOptions;
use std::os::unix::fs::OpenOptionsExt;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};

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

/// Starts `launch`; output goes to `log` (appended) or is inherited.
pub fn spawn(launch: &Launch, log: Option<&Path>) -> std::io::Result<Child> {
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
    pdeathsig_on_spawn(&mut cmd);
    cmd.spawn()
}

/// If the supervisor dies (even by SIGKILL), its services get SIGTERM rather than running on
/// unsupervised and holding the streams. `pre_exec` is the one `unsafe` left in the crate:
/// the standard library cannot check what the closure does between fork and exec.
#[allow(unsafe_code)]
fn pdeathsig_on_spawn(cmd: &mut Command) {
    use rustix::process::{Pid, Signal, getppid, set_parent_process_death_signal};
    // SAFETY: the closure runs in the child between fork and exec; it only makes the prctl and
    // getppid system calls (rustix: no allocation, no locks), which are async-signal-safe.
    unsafe {
        cmd.pre_exec(|| {
            set_parent_process_death_signal(Some(Signal::TERM))?;
            // The parent died before the prctl: the death signal will never come.
            if getppid() == Some(Pid::INIT) {
                return Err(std::io::Error::other("supervisor exited during spawn"));
            }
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
