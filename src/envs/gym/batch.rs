//! A batch of Gymnasium environments in one worker: reset, step and draw them together.

use super::protocol::*;
use super::worker::*;
use super::*;
use crate::envs::{EnvSpec, Error, Frame, Result, Shape, Step, check_action, check_state};
use std::collections::VecDeque;
use std::io::{BufReader, BufWriter, Read};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// A running worker and its batch of environments.
pub struct GymBatch {
    pub(super) info: GymInfo,
    spec: EnvSpec,
    worker: Worker,
}

impl std::fmt::Debug for GymBatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "GymBatch({} × {}, pid {})", self.info.id, self.info.batch, self.pid())
    }
}

/// Starts the worker's interpreter so that nothing but the standard library and the
/// interpreter's own site-packages can be imported: `-I` (isolated: no script folder or current
/// folder on `sys.path`, no user site, every `PYTHON*` variable ignored), those variables also
/// removed from its environment, its code written to a file in a folder of its own (created
/// 0700 by this process, so no other user can put a module beside it or swap the file) which
/// is also its working folder. A module planted in the temp folder or the server's folder is
/// never imported (test `a_module_planted_in_the_temp_or_current_folder_is_never_imported`).
fn start_isolated(
    py: &str,
    id: &str,
    n: usize,
) -> std::result::Result<(std::process::Child, tempfile::TempDir), String> {
    let home = tempfile::Builder::new()
        .prefix("preflab-gym-")
        .tempdir()
        .map_err(|e| format!("cannot make the worker's folder: {e}"))?;
    let script = home.path().join("worker.py");
    std::fs::write(&script, WORKER_SOURCE).map_err(|e| format!("cannot write the worker's code: {e}"))?;
    let mut cmd = Command::new(py);
    cmd.arg("-I").arg("-W").arg("ignore").arg(&script).arg(id).arg(n.to_string());
    for (key, _) in std::env::vars_os() {
        if key.to_string_lossy().starts_with("PYTHON") {
            cmd.env_remove(&key);
        }
    }
    let child = cmd
        .current_dir(home.path())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| {
            format!(
                "cannot start Python ({py:?}: {e}); install Python 3 with `pip install -r \
                 scripts/requirements.txt`, or set PREFLAB_PYTHON to an interpreter that has gymnasium and mujoco"
            )
        })?;
    Ok((child, home))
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
        if !is_valid_id(id) {
            return Err(fail("a Gymnasium id is letters, digits and -_/:. (e.g. gym:Hopper-v4)".into()));
        }
        let (mut child, home) = start_isolated(py, id, n).map_err(fail)?;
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
            _home: home,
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

    /// The renderer's pictures of stored states (rows of the `nq` state values) of an
    /// environment that is not a MuJoCo one, as frames.
    pub fn pictures(&mut self, states: &[Vec<f64>]) -> Result<Vec<Frame>> {
        let [h, w] = self.picture_size()?;
        if states.is_empty() || states.len() > MAX_DRAW_ROWS {
            return Err(self.fail(format!("{} states are not 1 to {MAX_DRAW_ROWS}", states.len())));
        }
        let mut msg = vec![5u8];
        msg.extend((states.len() as u32).to_le_bytes());
        for s in states {
            check_state(&self.spec, s)?;
            s.iter().for_each(|v| msg.extend(v.to_le_bytes()));
        }
        let r = self.call(&msg, states.len() * h * w * 3)?;
        r.chunks_exact(h * w * 3).map(|rgb| picture_frame(&self.spec.name, rgb, w, h)).collect()
    }

    /// The renderer's pictures of the running environments `which`, as they are now.
    pub fn snapshots(&mut self, which: &[usize]) -> Result<Vec<Frame>> {
        let [h, w] = self.picture_size()?;
        let n = self.len();
        let mut mask = vec![0u8; n];
        for &i in which {
            if i >= n {
                return Err(self.fail(format!("environment {i} of {n}")));
            }
            mask[i] = 1;
        }
        let mut msg = vec![6u8];
        msg.extend(&mask);
        let picked: Vec<usize> = (0..n).filter(|&i| mask[i] == 1).collect();
        let r = self.call(&msg, picked.len() * h * w * 3)?;
        let frames: Vec<Frame> = r
            .chunks_exact(h * w * 3)
            .map(|rgb| picture_frame(&self.spec.name, rgb, w, h))
            .collect::<Result<_>>()?;
        // In the order asked (the worker answers in batch order, each once).
        Ok(which
            .iter()
            .map(|i| frames[picked.iter().position(|p| p == i).expect("picked")].clone())
            .collect())
    }

    fn picture_size(&self) -> Result<[usize; 2]> {
        match (self.info.rendered(), self.info.render) {
            (true, Some(size)) => Ok(size),
            (true, None) => {
                Err(self.fail("it cannot render rgb_array pictures, so it cannot be drawn".into()))
            }
            (false, _) => Err(self.fail("a MuJoCo environment is drawn from its geoms, not rendered".into())),
        }
    }

    fn fail(&self, problem: String) -> Error {
        self.worker.fail(problem)
    }

    fn call(&mut self, msg: &[u8], want: usize) -> Result<Vec<u8>> {
        self.worker.call(msg, want)
    }
}

/// One picture of `env` (`w`×`h` RGB bytes, rows top to bottom) as a frame: the image filling a view
/// of `w`×`h` world units, so the browser keeps its aspect.
fn picture_frame(env: &str, rgb: &[u8], w: usize, h: usize) -> Result<Frame> {
    use base64::Engine;
    let mut png = Vec::with_capacity(rgb.len() / 4);
    let encoded = (|| {
        let mut e = png::Encoder::new(&mut png, w as u32, h as u32);
        e.set_color(png::ColorType::Rgb);
        e.set_depth(png::BitDepth::Eight);
        let mut writer = e.write_header()?;
        writer.write_image_data(rgb)?;
        writer.finish()
    })();
    encoded.map_err(|e| Error::Gym {
        env: env.to_string(),
        problem: format!("a picture could not be encoded: {e}"),
    })?;
    let url = format!("data:image/png;base64,{}", base64::engine::general_purpose::STANDARD.encode(&png));
    let (w, h) = (w as f64, h as f64);
    Ok(Frame {
        view: [0.0, 0.0, w, h],
        shapes: vec![Shape::Image { at: [0.0, 0.0], size: [w, h], png: url }],
    })
}
