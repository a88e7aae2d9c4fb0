//! The worker process: started with the compiled-in `worker.py`, frames written to its
//! stdin and read from its stdout under a reply deadline, its death named with its exit status
//! and the end of its stderr.

use super::*;
use crate::envs::{Error, Result};
use std::collections::VecDeque;
use std::io::{BufReader, BufWriter, Read, Write};
use std::process::{Child, ChildStdin, ChildStdout};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The worker process: its pipes, the end of its stderr, and whether it has failed.
pub(super) struct Worker {
    /// `gym:<id>`, for errors.
    pub(super) env: String,
    pub(super) child: Child,
    pub(super) stdin: BufWriter<Timed<ChildStdin>>,
    pub(super) stdout: BufReader<Timed<ChildStdout>>,
    pub(super) stderr: Arc<Mutex<VecDeque<u8>>>,
    /// Set once the worker has failed: every later call answers this.
    pub(super) dead: Option<String>,
    /// How long one request and its reply may take before the worker counts as hung
    /// (`None`: for ever).
    pub(super) timeout: Option<Duration>,
    /// The worker's own folder (its code and working folder), removed after it exits.
    pub(super) _home: tempfile::TempDir,
}

/// How long a worker may take to answer (`PREFLAB_WORKER_TIMEOUT`, seconds, `0` or `off` for no
/// limit; default 120: a step takes well under a millisecond, starting a worker a few seconds).
pub(super) fn reply_timeout() -> Option<Duration> {
    let default = Some(Duration::from_secs(120));
    match std::env::var("PREFLAB_WORKER_TIMEOUT") {
        Err(_) => default,
        Ok(v) if v == "off" => None,
        Ok(v) => match v.parse::<f64>().ok().map(Duration::try_from_secs_f64) {
            Some(Ok(d)) if d.is_zero() => None,
            Some(Ok(d)) => Some(d),
            _ => default,
        },
    }
}

/// One end of a worker's pipe whose reads and writes give up at a deadline: each first polls
/// the descriptor until it is ready, and fails with `TimedOut` once the deadline has passed.
/// So a hung worker cannot block preflab, neither while it is sent a request (a full pipe) nor
/// part-way through a reply.
pub(super) struct Timed<T> {
    pub(super) io: T,
    pub(super) deadline: Option<Instant>,
}

impl<T> Timed<T> {
    pub(super) fn new(io: T) -> Timed<T> {
        Timed { io, deadline: None }
    }
}

#[cfg(unix)]
pub(super) fn ready(
    fd: std::os::fd::RawFd,
    events: libc::c_short,
    deadline: Option<Instant>,
) -> std::io::Result<()> {
    let Some(deadline) = deadline else { return Ok(()) };
    let mut p = libc::pollfd { fd, events, revents: 0 };
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let ms = i32::try_from(left.as_millis()).unwrap_or(i32::MAX);
        // SAFETY: one valid pollfd, for the length given.
        match unsafe { libc::poll(&mut p, 1, ms) } {
            0 => return Err(std::io::Error::new(std::io::ErrorKind::TimedOut, "the worker did not answer")),
            r if r < 0 => {
                let e = std::io::Error::last_os_error();
                if e.kind() != std::io::ErrorKind::Interrupted {
                    return Err(e);
                }
            }
            // Ready, closed or failed: the read or write says which.
            _ => return Ok(()),
        }
    }
}

impl<T: Read + std::os::fd::AsRawFd> Read for Timed<T> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        ready(self.io.as_raw_fd(), libc::POLLIN, self.deadline)?;
        self.io.read(buf)
    }
}

impl<T: Write + std::os::fd::AsRawFd> Write for Timed<T> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        ready(self.io.as_raw_fd(), libc::POLLOUT, self.deadline)?;
        self.io.write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.io.flush()
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Worker {
    pub(super) fn fail(&self, problem: String) -> Error {
        Error::Gym { env: self.env.clone(), problem }
    }

    /// Sends `msg`, then reads the reply, which must hold `want` bytes.
    pub(super) fn call(&mut self, msg: &[u8], want: usize) -> Result<Vec<u8>> {
        if let Some(why) = &self.dead {
            return Err(self.fail(why.clone()));
        }
        self.arm();
        let sent = self
            .stdin
            .write_all(&(msg.len() as u32).to_le_bytes())
            .and_then(|_| self.stdin.write_all(msg))
            .and_then(|_| self.stdin.flush());
        if let Err(e) = sent {
            return Err(self.broken(e));
        }
        self.reply(Some(want))
    }

    /// Starts the clock of one request: its writes and reads must be done by the deadline.
    pub(super) fn arm(&mut self) {
        let deadline = self.timeout.and_then(|t| Instant::now().checked_add(t));
        self.stdin.get_mut().deadline = deadline;
        self.stdout.get_mut().deadline = deadline;
    }

    /// The error for a pipe that failed: the worker hung (then it is killed) or died.
    pub(super) fn broken(&mut self, e: std::io::Error) -> Error {
        if e.kind() != std::io::ErrorKind::TimedOut {
            return self.died();
        }
        let _ = self.child.kill();
        let why = format!(
            "the Gymnasium worker (pid {}) did not answer within {} s and was killed \
             (PREFLAB_WORKER_TIMEOUT sets the limit)",
            self.child.id(),
            self.timeout.map_or(0.0, |t| t.as_secs_f64())
        );
        self.dead = Some(why.clone());
        self.fail(why)
    }

    /// Reads one reply; `want` is the answer's exact size (`None`: the description).
    pub(super) fn reply(&mut self, want: Option<usize>) -> Result<Vec<u8>> {
        let mut head = [0u8; 5];
        if let Err(e) = self.stdout.read_exact(&mut head) {
            return Err(self.broken(e));
        }
        let len = u32::from_le_bytes([head[0], head[1], head[2], head[3]]) as usize;
        let body = len.checked_sub(1).ok_or_else(|| self.fail("the worker sent an empty frame".into()))?;
        let status = head[4];
        let limit = match (status, want) {
            (0, Some(w)) if body != w => {
                let why = format!("protocol error: a reply of {body} bytes where {w} were due");
                self.dead = Some(why.clone());
                return Err(self.fail(why));
            }
            (0, Some(w)) => w,
            (0, None) => MAX_INFO_BYTES,
            _ => MAX_ERROR_BYTES,
        };
        if body > limit {
            let why = format!("protocol error: a reply of {body} bytes (at most {limit})");
            self.dead = Some(why.clone());
            return Err(self.fail(why));
        }
        let mut buf = vec![0u8; body];
        if let Err(e) = self.stdout.read_exact(&mut buf) {
            return Err(self.broken(e));
        }
        if status != 0 {
            let problem = String::from_utf8_lossy(&buf).into_owned();
            if want.is_none() {
                self.dead = Some(problem.clone());
            }
            return Err(self.fail(problem));
        }
        Ok(buf)
    }

    /// The error for a worker whose pipes closed: its exit status and the end of its stderr.
    pub(super) fn died(&mut self) -> Error {
        let pid = self.child.id();
        let mut status = None;
        for _ in 0..100 {
            if let Ok(Some(s)) = self.child.try_wait() {
                status = Some(s);
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let how = match status {
            Some(s) => describe_exit(s),
            None => "stopped answering".into(),
        };
        std::thread::sleep(std::time::Duration::from_millis(20));
        let tail = {
            let t = self.stderr.lock().unwrap_or_else(|p| p.into_inner());
            String::from_utf8_lossy(&t.iter().copied().collect::<Vec<u8>>()).trim().to_string()
        };
        let last =
            tail.lines().rev().take(6).collect::<Vec<_>>().into_iter().rev().collect::<Vec<_>>().join(" | ");
        let why = if last.is_empty() {
            format!("the Gymnasium worker (pid {pid}) died: {how}")
        } else {
            format!("the Gymnasium worker (pid {pid}) died: {how}; its last output: {last}")
        };
        self.dead = Some(why.clone());
        self.fail(why)
    }
}

pub(super) fn describe_exit(s: std::process::ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = s.signal() {
            let name = match sig {
                9 => " (SIGKILL)",
                11 => " (SIGSEGV)",
                15 => " (SIGTERM)",
                6 => " (SIGABRT)",
                _ => "",
            };
            return format!("killed by signal {sig}{name}");
        }
    }
    match s.code() {
        Some(c) => format!("exited with status {c}"),
        None => "exited".into(),
    }
}

pub(super) fn f64s(b: &[u8]) -> Vec<f64> {
    b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()
}
