//! The control channel between the launcher and each stage process: a pipe of its own,
//! not the stage's stdout, which stays the stage's to print on (the launcher forwards
//! it, prefixed by the stage's name).
//!
//! The launcher (`attach`) gives every stage process the write end of a pipe as file
//! descriptor [`CONTROL_FD`] (3) and says so in the environment ([`CONTROL_FD_ENV`]). The
//! stage writes one line per message:
//!
//! - `ready` once every port of the stage exists ([`send_ready`]): the launcher starts the
//!   capture only when every other stage said it, and raises a restarted stage's
//!   recovery event only after it;
//! - `profile {JSON}` at a clean end ([`send_profile`]): the stage's
//!   [`StageProfile`], for the run's report.
//!
//! A program of the graph (`exec`) in any language does the same: in Python,
//! `os.write(int(os.environ["FACETRACK_CONTROL_FD"]), b"ready\n")`
//! (`tools/facetrack_sink.py`). A stage started by hand, without a launcher (no
//! [`CONTROL_FD_ENV`]), writes these lines on its stdout for the person who started it.
//!
//! ```
//! use facetrack::pipeline::control::{self, ControlLine};
//! assert!(matches!(control::parse("ready"), Ok(ControlLine::Ready)));
//! assert!(control::parse("done").is_err());
//! ```

use std::io::Write;
use std::sync::{Mutex, OnceLock};

use super::profile::StageProfile;

/// The file descriptor of the control pipe's write end in a stage process.
pub const CONTROL_FD: i32 = 3;

/// The environment variable that tells a stage process its control descriptor.
pub const CONTROL_FD_ENV: &str = "FACETRACK_CONTROL_FD";

/// The line that says a stage is ready.
pub const READY_LINE: &str = "ready";

/// The prefix of the line that carries a stage's profile.
pub const PROFILE_PREFIX: &str = "profile ";

/// One message of the control channel.
#[derive(Debug)]
pub enum ControlLine {
    /// Every port of the stage exists.
    Ready,
    /// The stage ended cleanly with this profile.
    Profile(Box<StageProfile>),
}

/// Why a control line was refused.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// The line is neither `ready` nor `profile {JSON}`.
    #[error("unknown control line {0:?} (expected `ready` or `profile {{JSON}}`)")]
    Unknown(String),
    /// The profile's JSON is unreadable.
    #[error("unreadable profile line: {0}")]
    Profile(String),
    /// The control descriptor could not be written.
    #[error("cannot write the control channel (fd {fd}, {CONTROL_FD_ENV}): {source}")]
    Write {
        /// The descriptor.
        fd: i32,
        /// The error.
        source: std::io::Error,
    },
    /// The control environment variable does not name an open descriptor.
    #[error(
        "{CONTROL_FD_ENV}={value:?} is not an open file descriptor (the launcher sets it; \
         unset it to run a stage by hand)"
    )]
    BadFd {
        /// The variable's value.
        value: String,
    },
}

/// Reads one line of the control channel.
pub fn parse(line: &str) -> Result<ControlLine, ControlError> {
    if line == READY_LINE {
        return Ok(ControlLine::Ready);
    }
    if let Some(json) = line.strip_prefix(PROFILE_PREFIX) {
        return StageProfile::from_json_line(json)
            .map(|p| ControlLine::Profile(Box::new(p)))
            .map_err(|e| ControlError::Profile(e.to_string()));
    }
    Err(ControlError::Unknown(line.chars().take(80).collect()))
}

/// Where this process's control lines go: the launcher's pipe, or stdout without one.
enum Sink {
    Pipe(i32, std::fs::File),
    Stdout,
}

/// The descriptor `value` names, if it is a number and an open descriptor.
fn open_fd(value: &str) -> Option<i32> {
    let fd = value.trim().parse::<i32>().ok().filter(|&fd| fd >= 0)?;
    // SAFETY: fcntl(F_GETFD) only asks whether `fd` is open; it changes nothing.
    (unsafe { libc::fcntl(fd, libc::F_GETFD) } != -1).then_some(fd)
}

fn sink() -> Result<&'static Mutex<Sink>, ControlError> {
    static SINK: OnceLock<Result<Mutex<Sink>, String>> = OnceLock::new();
    let s = SINK.get_or_init(|| {
        let Some(value) = std::env::var_os(CONTROL_FD_ENV) else {
            return Ok(Mutex::new(Sink::Stdout));
        };
        let value = value.to_string_lossy().into_owned();
        let fd = open_fd(&value).ok_or_else(|| value.clone())?;
        // SAFETY: the launcher gave this process `fd` for its control lines alone
        // ([`attach`]); it is open (checked above) and owned here from now on, once.
        let file = unsafe { <std::fs::File as std::os::fd::FromRawFd>::from_raw_fd(fd) };
        Ok(Mutex::new(Sink::Pipe(fd, file)))
    });
    s.as_ref().map_err(|value| ControlError::BadFd {
        value: value.clone(),
    })
}

fn send(line: &str) -> Result<(), ControlError> {
    let mut sink = sink()?.lock().unwrap_or_else(|p| p.into_inner());
    match &mut *sink {
        Sink::Pipe(fd, file) => {
            let fd = *fd;
            writeln!(file, "{line}")
                .and_then(|()| file.flush())
                .map_err(|source| ControlError::Write { fd, source })
        }
        Sink::Stdout => {
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "{line}");
            let _ = out.flush();
            Ok(())
        }
    }
}

/// Tells the launcher that every port of this stage exists.
pub fn send_ready() -> Result<(), ControlError> {
    send(READY_LINE)
}

/// Gives the launcher this stage's profile (at a clean end).
pub fn send_profile(profile: &StageProfile) -> Result<(), ControlError> {
    let json = serde_json::to_string(profile).map_err(|e| ControlError::Profile(e.to_string()))?;
    send(&format!("{PROFILE_PREFIX}{json}"))
}

/// The launcher's end of one stage process's control pipe, while the process starts.
pub(crate) struct Attached {
    reader: std::io::PipeReader,
    writer: std::io::PipeWriter,
}

impl Attached {
    /// The read end, once the process was started (the launcher's copy of the write end
    /// is closed here, so the reader sees the end of the stream when the process exits).
    pub(crate) fn started(self) -> std::io::PipeReader {
        drop(self.writer);
        self.reader
    }
}

/// Gives the process `cmd` will start a control pipe at [`CONTROL_FD`].
pub(crate) fn attach(cmd: &mut std::process::Command) -> std::io::Result<Attached> {
    use std::os::fd::AsRawFd;
    use std::os::unix::process::CommandExt;
    let (reader, writer) = std::io::pipe()?;
    let fd = writer.as_raw_fd();
    cmd.env(CONTROL_FD_ENV, CONTROL_FD.to_string());
    // SAFETY: between fork and exec the closure calls only dup2 and fcntl, which are
    // async-signal-safe, and allocates nothing.
    unsafe {
        cmd.pre_exec(move || {
            // dup2 gives the copy at CONTROL_FD no close-on-exec flag; if the pipe already
            // is at CONTROL_FD, its flag is cleared instead.
            let r = if fd == CONTROL_FD {
                libc::fcntl(fd, libc::F_SETFD, 0)
            } else {
                libc::dup2(fd, CONTROL_FD)
            };
            if r == -1 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    Ok(Attached { reader, writer })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::BufRead;

    #[test]
    fn the_lines_are_read_back_and_others_refused() {
        assert!(matches!(parse("ready"), Ok(ControlLine::Ready)));
        assert!(matches!(parse("ready "), Err(ControlError::Unknown(_))));
        assert!(matches!(parse("profile {"), Err(ControlError::Profile(_))));
        assert!(matches!(parse("hello"), Err(ControlError::Unknown(_))));
    }

    #[test]
    fn a_control_fd_must_be_an_open_descriptor_and_the_error_names_the_variable() {
        assert_eq!(open_fd("x"), None);
        assert_eq!(open_fd("-1"), None);
        // A descriptor this process does not have open.
        assert_eq!(open_fd("98765"), None);
        let f = std::fs::File::open("/dev/null").unwrap();
        let fd = std::os::fd::AsRawFd::as_raw_fd(&f);
        assert_eq!(open_fd(&format!(" {fd}\n")), Some(fd));
        let e = ControlError::BadFd {
            value: "98765".into(),
        }
        .to_string();
        assert!(
            e.contains("FACETRACK_CONTROL_FD=\"98765\" is not an open file descriptor")
                && e.contains("unset it to run a stage by hand"),
            "{e}"
        );
    }

    #[test]
    fn a_child_writes_on_fd_3_and_its_stdout_stays_its_own() {
        let mut cmd = std::process::Command::new("sh");
        cmd.arg("-c")
            .arg("echo hello; echo ready >&\"$FACETRACK_CONTROL_FD\"")
            .stdout(std::process::Stdio::piped());
        let pipe = attach(&mut cmd).unwrap();
        let mut child = cmd.spawn().unwrap();
        let reader = pipe.started();
        let control: Vec<String> = std::io::BufReader::new(reader)
            .lines()
            .map(|l| l.unwrap())
            .collect();
        let mut stdout = String::new();
        std::io::Read::read_to_string(child.stdout.as_mut().unwrap(), &mut stdout).unwrap();
        assert!(child.wait().unwrap().success());
        assert_eq!(control, vec!["ready".to_string()]);
        assert_eq!(stdout, "hello\n");
    }
}
