//! Gymnasium environments through a Python worker: `gym:<id>` (`gym:Hopper-v4`,
//! `gym:AdroitHandPen-v1`) wherever a built-in environment name is accepted.
//!
//! preflab starts `python -c <gym_worker.py> <id> <n>` (the worker's source is compiled in, so
//! the binary needs no files beside it; the interpreter is `PREFLAB_PYTHON`, else `python3`)
//! and exchanges binary frames with it over its stdin and stdout; the protocol is described at
//! the top of `gym_worker.py`. A worker holds a batch of `n` environments ([`GymBatch`]); a
//! [`GymEnv`] is a batch of one behind the [`Env`] trait.
//!
//! Failures are named: Python missing (which interpreter, how to set another), a package
//! missing (which, and the pip line), an unknown id, and a worker that died (its exit status
//! and the end of its stderr). Every reply's size is checked against what the request must
//! produce before anything is allocated. The worker dies with preflab: it exits at EOF on its
//! stdin, Linux kills it when preflab dies (`PR_SET_PDEATHSIG`), and dropping the handle kills it.

use super::mujoco_draw::Drawing;
use super::{BoxSpace, Env, EnvSpec, Error, Frame, Result, Step, check_action, check_state};
use serde::Deserialize;
use std::collections::{HashMap, VecDeque};
use std::io::{BufReader, BufWriter, Read, Write};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The prefix that marks a Gymnasium environment id.
pub const PREFIX: &str = "gym:";

/// The worker's source, run with `python -c`.
const WORKER_SOURCE: &str = include_str!("gym_worker.py");

/// The most environments one worker runs.
pub const MAX_BATCH: usize = 256;

/// The most bytes of the worker's description (its first reply).
const MAX_INFO_BYTES: usize = 16 << 20;

/// The most bytes of an error message from the worker.
const MAX_ERROR_BYTES: usize = 1 << 20;

/// The most states one geometry request may carry.
pub const MAX_DRAW_ROWS: usize = 20_000;

/// How much of the worker's stderr is kept for error messages.
const STDERR_TAIL: usize = 4096;

/// The Python interpreter that runs workers: `PREFLAB_PYTHON`, else `python3`.
pub fn python() -> String {
    std::env::var("PREFLAB_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// A box space as the worker sends it: `null` for an infinite bound.
#[derive(Debug, Clone, Deserialize)]
struct RawBox {
    low: Vec<Option<f64>>,
    high: Vec<Option<f64>>,
}

impl RawBox {
    fn to_box(&self) -> BoxSpace {
        BoxSpace {
            low: self.low.iter().map(|v| v.unwrap_or(f64::NEG_INFINITY)).collect(),
            high: self.high.iter().map(|v| v.unwrap_or(f64::INFINITY)).collect(),
        }
    }
}

/// One MuJoCo geom of the model, as the worker describes it.
#[derive(Debug, Clone, Deserialize)]
pub struct GeomInfo {
    /// `mjtGeom`: 0 plane, 2 sphere, 3 capsule, 4 ellipsoid, 5 cylinder, 6 box, 7 mesh.
    #[serde(rename = "type")]
    pub kind: u8,
    /// `geom_size` (meaning depends on the type).
    pub size: [f64; 3],
    /// Colour: the geom's own, or an untextured material's where the geom keeps the default.
    pub rgba: [f64; 4],
    /// Visibility group (MuJoCo shows 0-2 by default).
    pub group: i32,
    /// The body it belongs to.
    pub body: usize,
    /// Bounding box in the geom's frame: centre (3), half sizes (3).
    pub aabb: [f64; 6],
}

/// What a worker says of its environment when it starts.
#[derive(Debug, Clone, Deserialize)]
pub struct GymInfo {
    /// The Gymnasium id (without `gym:`).
    pub id: String,
    /// Environments in the worker.
    pub batch: usize,
    /// Gymnasium's version.
    pub gymnasium: String,
    /// MuJoCo's version.
    pub mujoco: String,
    observation_space: RawBox,
    action_space: RawBox,
    /// The TimeLimit of the registration.
    pub max_episode_steps: usize,
    /// Seconds per step.
    pub dt: f64,
    /// MuJoCo's `nq`.
    pub nq: usize,
    /// MuJoCo's `nv`.
    pub nv: usize,
    /// Joint names, in model order.
    pub joints: Vec<String>,
    /// The model's reference pose.
    pub qpos0: Vec<f64>,
    /// Every geom of the model.
    pub geoms: Vec<GeomInfo>,
}

impl GymInfo {
    /// The environment's description in preflab's terms.
    pub fn spec(&self) -> EnvSpec {
        let names = (0..self.nq).map(|i| format!("qpos{i}")).chain((0..self.nv).map(|i| format!("qvel{i}")));
        EnvSpec {
            name: format!("{PREFIX}{}", self.id),
            reference: format!(
                "Gymnasium {} (gymnasium {}, MuJoCo {})",
                self.id, self.gymnasium, self.mujoco
            ),
            observation_space: self.observation_space.to_box(),
            action_space: self.action_space.to_box(),
            max_episode_steps: self.max_episode_steps,
            state_names: names.collect(),
        }
    }

    fn check(&self) -> std::result::Result<(), String> {
        let (o, a) = (&self.observation_space, &self.action_space);
        if o.low.len() != o.high.len() || a.low.len() != a.high.len() || a.low.is_empty() {
            return Err("the worker described malformed spaces".into());
        }
        if self.qpos0.len() != self.nq || self.batch == 0 {
            return Err("the worker described a malformed model".into());
        }
        Ok(())
    }
}

/// The result of stepping one environment of a batch.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchStep {
    /// The step itself.
    pub step: Step,
    /// MuJoCo state `qpos ++ qvel` after the step.
    pub state: Vec<f64>,
}

/// The worker process: its pipes, the end of its stderr, and whether it has failed.
struct Worker {
    /// `gym:<id>`, for errors.
    env: String,
    child: Child,
    stdin: BufWriter<Timed<ChildStdin>>,
    stdout: BufReader<Timed<ChildStdout>>,
    stderr: Arc<Mutex<VecDeque<u8>>>,
    /// Set once the worker has failed: every later call answers this.
    dead: Option<String>,
    /// How long one request and its reply may take before the worker counts as hung
    /// (`None`: for ever).
    timeout: Option<Duration>,
}

/// How long a worker may take to answer (`PREFLAB_WORKER_TIMEOUT`, seconds, `0` or `off` for no
/// limit; default 120: a step takes well under a millisecond, starting a worker a few seconds).
fn reply_timeout() -> Option<Duration> {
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
struct Timed<T> {
    io: T,
    deadline: Option<Instant>,
}

impl<T> Timed<T> {
    fn new(io: T) -> Timed<T> {
        Timed { io, deadline: None }
    }
}

#[cfg(unix)]
fn ready(fd: std::os::fd::RawFd, events: libc::c_short, deadline: Option<Instant>) -> std::io::Result<()> {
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

/// A running worker and its batch of environments.
pub struct GymBatch {
    info: GymInfo,
    spec: EnvSpec,
    worker: Worker,
}

impl std::fmt::Debug for GymBatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GymBatch({} × {}, pid {})", self.info.id, self.info.batch, self.pid())
    }
}

impl GymBatch {
    /// Starts a worker with `n` environments `id` (without the `gym:` prefix).
    pub fn spawn(id: &str, n: usize) -> Result<GymBatch> {
        GymBatch::spawn_with(&python(), id, n)
    }

    /// [`GymBatch::spawn`] with the interpreter `py`.
    pub fn spawn_with(py: &str, id: &str, n: usize) -> Result<GymBatch> {
        let env = format!("{PREFIX}{id}");
        let fail = |problem: String| Error::Gym { env: env.clone(), problem };
        if !(1..=MAX_BATCH).contains(&n) {
            return Err(fail(format!("a worker runs 1 to {MAX_BATCH} environments, not {n}")));
        }
        if id.is_empty()
            || id.len() > 200
            || !id.chars().all(|c| c.is_ascii_alphanumeric() || "-_/:.".contains(c))
        {
            return Err(fail("a Gymnasium id is letters, digits and -_/:. (e.g. gym:Hopper-v4)".into()));
        }
        let mut child = Command::new(py)
            .arg("-c")
            .arg(WORKER_SOURCE)
            .arg(id)
            .arg(n.to_string())
            .env("PYTHONWARNINGS", "ignore")
            // The worker reads no relative path; a library's stray files land in the temp dir.
            .current_dir(std::env::temp_dir())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                fail(format!(
                    "cannot start Python ({py:?}: {e}); install Python 3 with `pip install -r \
                     scripts/requirements.txt`, or set PREFLAB_PYTHON to an interpreter that has gymnasium and mujoco"
                ))
            })?;
        let stderr = Arc::new(Mutex::new(VecDeque::with_capacity(STDERR_TAIL)));
        if let Some(mut err) = child.stderr.take() {
            let tail = stderr.clone();
            std::thread::spawn(move || {
                let mut buf = [0u8; 1024];
                while let Ok(k) = err.read(&mut buf) {
                    if k == 0 {
                        break;
                    }
                    let mut t = tail.lock().unwrap_or_else(|p| p.into_inner());
                    t.extend(&buf[..k]);
                    let extra = t.len().saturating_sub(STDERR_TAIL);
                    t.drain(..extra);
                }
            });
        }
        let (stdin, stdout) = (child.stdin.take(), child.stdout.take());
        let (Some(stdin), Some(stdout)) = (stdin, stdout) else {
            return Err(fail("the worker's pipes could not be opened".into()));
        };
        let mut worker = Worker {
            env: env.clone(),
            child,
            stdin: BufWriter::new(Timed::new(stdin)),
            stdout: BufReader::new(Timed::new(stdout)),
            stderr,
            dead: None,
            timeout: reply_timeout(),
        };
        worker.arm();
        let hello = worker.reply(None)?;
        let info: GymInfo = serde_json::from_slice(&hello)
            .map_err(|e| fail(format!("the worker's description is not valid: {e}")))?;
        info.check().map_err(fail)?;
        if info.batch != n {
            return Err(fail(format!("asked for {n} environments, the worker made {}", info.batch)));
        }
        Ok(GymBatch { spec: info.spec(), info, worker })
    }

    /// Sets how long a request and its reply may take before the worker counts as hung and is
    /// killed (default `PREFLAB_WORKER_TIMEOUT`, else 120 s; `None`: no limit).
    pub fn set_reply_timeout(&mut self, limit: Option<Duration>) {
        self.worker.timeout = limit;
    }

    /// The model and spaces.
    pub fn info(&self) -> &GymInfo {
        &self.info
    }

    /// The environment's description (`name` is `gym:<id>`).
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Environments in the batch.
    pub fn len(&self) -> usize {
        self.info.batch
    }

    /// Never: a worker holds at least one environment.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// The worker's process id.
    pub fn pid(&self) -> u32 {
        self.worker.child.id()
    }

    /// Whether the worker has failed for good (died, or broke the protocol): every call
    /// answers the same error, and a new worker is needed.
    pub fn is_dead(&self) -> bool {
        self.worker.dead.is_some()
    }

    fn state_len(&self) -> usize {
        self.info.nq + self.info.nv
    }

    /// Resets the environments whose seed is `Some`; returns every one's observation and
    /// state (the others' as they are).
    pub fn reset(&mut self, seeds: &[Option<u64>]) -> Result<Vec<(Vec<f64>, Vec<f64>)>> {
        let n = self.len();
        if seeds.len() != n {
            return Err(self.fail(format!("{} seeds for {n} environments", seeds.len())));
        }
        let mut msg = vec![1u8];
        msg.extend(seeds.iter().map(|s| u8::from(s.is_some())));
        seeds.iter().for_each(|s| msg.extend(s.unwrap_or(0).to_le_bytes()));
        let (d, s) = (self.spec.observation_space.dim(), self.state_len());
        let r = self.call(&msg, 8 * n * (d + s))?;
        let f = f64s(&r);
        Ok((0..n)
            .map(|i| (f[i * d..(i + 1) * d].to_vec(), f[n * d + i * s..n * d + (i + 1) * s].to_vec()))
            .collect())
    }

    /// Steps the environments whose action is `Some` (the others keep still and answer
    /// `None`). Actions are rounded to f32, the action spaces' dtype, as built-in envs do.
    pub fn step(&mut self, actions: &[Option<&[f64]>]) -> Result<Vec<Option<BatchStep>>> {
        let n = self.len();
        if actions.len() != n {
            return Err(self.fail(format!("{} actions for {n} environments", actions.len())));
        }
        let (d, a, s) = (self.spec.observation_space.dim(), self.spec.action_space.dim(), self.state_len());
        let mut msg = Vec::with_capacity(1 + n + 8 * n * a);
        msg.push(2u8);
        msg.extend(actions.iter().map(|x| u8::from(x.is_some())));
        for (i, act) in actions.iter().enumerate() {
            match act {
                Some(v) => {
                    check_action(&self.spec, i, v)?;
                    v.iter().for_each(|x| msg.extend(f64::from(*x as f32).to_le_bytes()));
                }
                None => (0..a).for_each(|_| msg.extend(0f64.to_le_bytes())),
            }
        }
        let r = self.call(&msg, 8 * n * (d + 1 + s) + n)?;
        let obs = f64s(&r[..8 * n * d]);
        let rew = f64s(&r[8 * n * d..8 * n * (d + 1)]);
        let flags = &r[8 * n * (d + 1)..8 * n * (d + 1) + n];
        let state = f64s(&r[8 * n * (d + 1) + n..]);
        Ok((0..n)
            .map(|i| {
                actions[i].map(|_| BatchStep {
                    step: Step {
                        obs: obs[i * d..(i + 1) * d].to_vec(),
                        reward: rew[i],
                        terminated: flags[i] & 1 != 0,
                        truncated: flags[i] & 2 != 0,
                    },
                    state: state[i * s..(i + 1) * s].to_vec(),
                })
            })
            .collect())
    }

    /// Puts environment `i` in MuJoCo state `qpos ++ qvel` with a fresh step count; returns
    /// its observation.
    pub fn set_state(&mut self, i: usize, state: &[f64]) -> Result<Vec<f64>> {
        check_state(&self.spec, state)?;
        if i >= self.len() {
            return Err(self.fail(format!("environment {i} of {}", self.len())));
        }
        let mut msg = vec![3u8];
        msg.extend((i as u32).to_le_bytes());
        state.iter().for_each(|v| msg.extend(v.to_le_bytes()));
        let d = self.spec.observation_space.dim();
        Ok(f64s(&self.call(&msg, 8 * d)?))
    }

    /// Each geom's world pose at each of `qpos` (rows of `nq`), by MuJoCo's forward
    /// kinematics: per row and geom, position (3) then rotation matrix (9, row-major).
    pub fn geom_poses(&mut self, qpos: &[f64]) -> Result<Vec<f64>> {
        let (nq, g) = (self.info.nq, self.info.geoms.len());
        if nq == 0 || !qpos.len().is_multiple_of(nq) || qpos.len() / nq > MAX_DRAW_ROWS {
            return Err(
                self.fail(format!("{} qpos values are not 1 to {MAX_DRAW_ROWS} rows of {nq}", qpos.len()))
            );
        }
        if let Some(i) = qpos.iter().position(|v| !v.is_finite()) {
            return Err(self.fail(format!("qpos value {i} is not finite")));
        }
        let m = qpos.len() / nq;
        let mut msg = vec![4u8];
        msg.extend((m as u32).to_le_bytes());
        qpos.iter().for_each(|v| msg.extend(v.to_le_bytes()));
        Ok(f64s(&self.call(&msg, 8 * m * g * 12)?))
    }

    fn fail(&self, problem: String) -> Error {
        self.worker.fail(problem)
    }

    fn call(&mut self, msg: &[u8], want: usize) -> Result<Vec<u8>> {
        self.worker.call(msg, want)
    }
}

impl Worker {
    fn fail(&self, problem: String) -> Error {
        Error::Gym { env: self.env.clone(), problem }
    }

    /// Sends `msg`, then reads the reply, which must hold `want` bytes.
    fn call(&mut self, msg: &[u8], want: usize) -> Result<Vec<u8>> {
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
    fn arm(&mut self) {
        let deadline = self.timeout.and_then(|t| Instant::now().checked_add(t));
        self.stdin.get_mut().deadline = deadline;
        self.stdout.get_mut().deadline = deadline;
    }

    /// The error for a pipe that failed: the worker hung (then it is killed) or died.
    fn broken(&mut self, e: std::io::Error) -> Error {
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
    fn reply(&mut self, want: Option<usize>) -> Result<Vec<u8>> {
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
    fn died(&mut self) -> Error {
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

fn describe_exit(s: std::process::ExitStatus) -> String {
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

fn f64s(b: &[u8]) -> Vec<f64> {
    b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect()
}

/// One Gymnasium environment behind preflab's [`Env`] trait: a worker with a batch of one.
/// The MuJoCo state comes back with every reply, so [`Env::state`] asks nothing.
#[derive(Debug)]
pub struct GymEnv {
    batch: GymBatch,
    /// Framed on the first picture asked for (rollouts that draw nothing never ask).
    drawing: Option<Drawing>,
    state: Vec<f64>,
}

impl GymEnv {
    /// Starts a worker for `id` (without `gym:`).
    pub fn spawn(id: &str) -> Result<GymEnv> {
        GymEnv::spawn_with(&python(), id)
    }

    /// [`GymEnv::spawn`] with the interpreter `py`.
    pub fn spawn_with(py: &str, id: &str) -> Result<GymEnv> {
        let batch = GymBatch::spawn_with(py, id, 1)?;
        let state = batch.info.qpos0.iter().copied().chain(std::iter::repeat_n(0.0, batch.info.nv)).collect();
        Ok(GymEnv { batch, drawing: None, state })
    }

    /// The worker's process id (tests kill it).
    pub fn pid(&self) -> u32 {
        self.batch.pid()
    }

    /// See [`GymBatch::set_reply_timeout`].
    pub fn set_reply_timeout(&mut self, limit: Option<Duration>) {
        self.batch.set_reply_timeout(limit);
    }

    /// The model and versions.
    pub fn info(&self) -> &GymInfo {
        self.batch.info()
    }

    /// Whether the worker has failed for good.
    pub fn is_dead(&self) -> bool {
        self.batch.is_dead()
    }
}

impl Env for GymEnv {
    fn spec(&self) -> &EnvSpec {
        self.batch.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<Vec<f64>> {
        let (obs, state) = self.batch.reset(&[Some(seed)])?.remove(0);
        self.state = state;
        Ok(obs)
    }

    fn reset_to(&mut self, state: &[f64]) -> Result<Vec<f64>> {
        let obs = self.batch.set_state(0, state)?;
        self.state = state.to_vec();
        Ok(obs)
    }

    fn state(&self) -> Vec<f64> {
        self.state.clone()
    }

    fn step(&mut self, action: &[f64]) -> Result<Step> {
        let s = self.batch.step(&[Some(action)])?.remove(0).expect("an active env answers");
        self.state = s.state;
        Ok(s.step)
    }

    fn frame(&mut self) -> Result<Frame> {
        let now = self.state.clone();
        Ok(self.frames_of(std::slice::from_ref(&now))?.remove(0))
    }

    fn frames_of(&mut self, states: &[Vec<f64>]) -> Result<Vec<Frame>> {
        let nq = self.batch.info.nq;
        let mut qpos = Vec::with_capacity(states.len() * nq);
        for s in states {
            check_state(self.batch.spec(), s)?;
            qpos.extend_from_slice(&s[..nq]);
        }
        if self.drawing.is_none() {
            self.drawing = Some(Drawing::new(&mut self.batch)?);
        }
        self.drawing.as_ref().expect("framed above").frames(&mut self.batch, &qpos)
    }

    fn qpos_qvel(&self) -> (Vec<f64>, Vec<f64>) {
        let nq = self.batch.info.nq;
        (self.state[..nq].to_vec(), self.state[nq..].to_vec())
    }
}

/// Workers kept for drawing, one per Gymnasium id, so the annotator page does not start
/// Python for every segment. A worker that died is replaced once per request.
#[derive(Debug, Default)]
pub struct DrawPool {
    workers: Mutex<HashMap<String, Arc<Mutex<GymEnv>>>>,
}

impl DrawPool {
    /// An empty pool.
    pub fn new() -> DrawPool {
        DrawPool::default()
    }

    /// The process id of the pool's worker for `env`, if one runs.
    pub fn worker_pid(&self, env: &str) -> Option<u32> {
        let id = env.strip_prefix(PREFIX).unwrap_or(env);
        let map = self.workers.lock().unwrap_or_else(|p| p.into_inner());
        map.get(id).map(|w| w.lock().unwrap_or_else(|p| p.into_inner()).pid())
    }

    /// The frames of `states` (rows of `qpos ++ qvel`) of `env` (`gym:<id>`).
    pub fn frames(&self, env: &str, states: &[Vec<f64>]) -> Result<Vec<Frame>> {
        let id = env.strip_prefix(PREFIX).unwrap_or(env);
        match self.draw_once(id, states)? {
            // The worker died and left the pool: a fresh one tries once more.
            (_, true) => self.draw_once(id, states)?.0,
            (got, false) => got,
        }
    }

    /// One try with the pool's worker for `id` (started if there is none): the answer, and
    /// whether the worker died (it is then out of the pool).
    fn draw_once(&self, id: &str, states: &[Vec<f64>]) -> Result<(Result<Vec<Frame>>, bool)> {
        let worker = {
            let mut map = self.workers.lock().unwrap_or_else(|p| p.into_inner());
            match map.get(id) {
                Some(w) => w.clone(),
                None => {
                    let w = Arc::new(Mutex::new(GymEnv::spawn(id)?));
                    map.insert(id.to_string(), w.clone());
                    w
                }
            }
        };
        let (got, dead) = {
            let mut w = worker.lock().unwrap_or_else(|p| p.into_inner());
            let got = w.frames_of(states);
            (got, w.is_dead())
        };
        if dead {
            self.workers.lock().unwrap_or_else(|p| p.into_inner()).remove(id);
        }
        Ok((got, dead))
    }
}
