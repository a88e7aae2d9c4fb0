//! A bounded property run over the readers of files people upload: D4RL and Minari HDF5,
//! Uni-RLHF pickles and preflab's JSON Lines labels. Valid files are written by preflab's own
//! writers, then mutated (bytes flipped, words overwritten with huge values, cut short,
//! ranges repeated) with a fixed seed. Every mutant must be read or refused with a message:
//! no panic, and no allocation over [`LIMIT`] (a counting allocator watches every request).
//! `PREFLAB_FUZZ_CASES` sets the mutants per reader (default 2000).

use preflab::data::labels::{Label, Segment};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

/// The largest single allocation a reader may ask for while reading a small file.
const LIMIT: usize = 1 << 30;

/// The system allocator, noting the largest request, refusing (null: the test aborts with
/// "memory allocation failed") any over four times the limit, so a bad reader fails the run
/// instead of the machine.
struct Counting;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        if layout.size() > 4 * LIMIT {
            return std::ptr::null_mut();
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        if new_size > 4 * LIMIT {
            return std::ptr::null_mut();
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn cases() -> usize {
    std::env::var("PREFLAB_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(2000)
}

/// One mutant of `good`.
fn mutate(good: &[u8], rng: &mut ChaCha8Rng) -> Vec<u8> {
    let mut b = good.to_vec();
    for _ in 0..rng.random_range(1..=4) {
        match rng.random_range(0..5) {
            0 => {
                let i = rng.random_range(0..b.len());
                b[i] ^= 1 << rng.random_range(0..8);
            }
            1 => {
                // A length or offset field read as huge.
                let i = rng.random_range(0..b.len().saturating_sub(8).max(1));
                let word: u64 = if rng.random_bool(0.5) { u64::MAX } else { 1 << rng.random_range(20..63) };
                for (k, byte) in word.to_le_bytes().iter().enumerate() {
                    if let Some(x) = b.get_mut(i + k) {
                        *x = *byte;
                    }
                }
            }
            2 => {
                let n = rng.random_range(0..b.len());
                b.truncate(n.max(1));
            }
            3 => {
                let i = rng.random_range(0..b.len());
                let v = rng.random();
                b[i] = v;
            }
            _ => {
                let i = rng.random_range(0..b.len());
                let n = rng.random_range(1..=64.min(b.len() - i));
                let chunk = b[i..i + n].to_vec();
                b.splice(i..i, chunk);
            }
        }
    }
    b
}

/// Runs `read` on `cases()` mutants of `good` written to `path`; returns (read, refused).
fn run(name: &str, good: &[u8], path: &Path, read: &dyn Fn(&Path) -> Result<(), String>) -> (usize, usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(name.len() as u64 * 7919);
    let (mut ok, mut refused) = (0, 0);
    for case in 0..cases() {
        let bytes = mutate(good, &mut rng);
        std::fs::write(path, &bytes).unwrap();
        LARGEST.store(0, Ordering::Relaxed);
        let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read(path)));
        let largest = LARGEST.load(Ordering::Relaxed);
        let kept = std::env::temp_dir().join(format!("preflab-fuzz-{name}-{case}"));
        match out {
            Err(_) => {
                std::fs::write(&kept, &bytes).unwrap();
                panic!("{name} case {case}: the reader panicked (input kept at {})", kept.display());
            }
            Ok(Ok(())) => ok += 1,
            Ok(Err(msg)) => {
                assert!(msg.len() > 10, "{name} case {case}: a refusal says what is wrong: {msg:?}");
                refused += 1;
            }
        }
        if largest > LIMIT {
            std::fs::write(&kept, &bytes).unwrap();
            panic!(
                "{name} case {case}: asked for {largest} bytes at once (input kept at {})",
                kept.display()
            );
        }
    }
    eprintln!("{name}: {} mutants, {ok} read, {refused} refused with a message", cases());
    (ok, refused)
}

fn small_dataset() -> preflab::data::Dataset {
    let cfg = preflab::data::generate::GenerateConfig {
        env: "point-maze-umaze".into(),
        policy: preflab::data::generate::PolicyKind::Medium,
        steps: 600,
        seed: 3,
    };
    preflab::data::generate::generate(&cfg, &mut |_| {}).unwrap()
}

#[test]
fn mutated_d4rl_files_are_read_or_refused_never_a_panic_or_a_huge_allocation() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.hdf5");
    preflab::data::d4rl::write(&small_dataset(), &good, preflab::data::d4rl::Precision::F32).unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let (_, refused) = run("d4rl", &bytes, &dir.path().join("m.hdf5"), &|p| {
        preflab::data::load(p).map(|_| ()).map_err(|e| e.to_string())
    });
    assert!(refused > cases() / 4, "the mutants are mostly broken files: {refused} refused");
}

#[test]
fn mutated_label_files_are_read_or_refused_never_a_panic() {
    let ds = small_dataset();
    let labels: Vec<Label> = (0..40)
        .map(|i| {
            let a = Segment { start: i * 5, len: 20 };
            let b = Segment { start: 300 + i * 5, len: 20 };
            Label::by_teacher(a, b, Some((i % 3) as f64 / 2.0), "oracle")
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    // preflab's JSON Lines, as the import reads it.
    let jsonl = dir.path().join("good.jsonl");
    preflab::data::labels::write_jsonl(&jsonl, &labels).unwrap();
    let bytes = std::fs::read(&jsonl).unwrap();
    run("jsonl", &bytes, &dir.path().join("m.jsonl"), &|p| {
        let text = std::fs::read(p).map_err(|e| e.to_string())?;
        let l = preflab::data::labels::parse_jsonl(&text[..], p).map_err(|e| e.to_string())?;
        preflab::data::labels::check_against(&l, &ds, p).map_err(|e| e.to_string())
    });
    // The Uni-RLHF triple: each pickle mutated in turn.
    let triple = dir.path().join("triple");
    std::fs::create_dir_all(&triple).unwrap();
    let summary =
        preflab::data::uni_rlhf::export(&labels, &ds, &triple, "preflab", "point-maze-umaze").unwrap();
    for part in [&summary.labels, &summary.indices_1, &summary.indices_2] {
        let good = std::fs::read(part).unwrap();
        let name = format!("pickle-{}", part.file_name().unwrap().to_string_lossy());
        let target = part.clone();
        run(&name, &good, &dir.path().join("scratch.pkl"), &|p| {
            std::fs::copy(p, &target).map_err(|e| e.to_string())?;
            let files = preflab::data::uni_rlhf::find(&triple, None).map_err(|e| e.to_string())?;
            preflab::data::uni_rlhf::import(&files, &ds).map(|_| ()).map_err(|e| e.to_string())
        });
        std::fs::write(part, &good).unwrap();
    }
}

/// Issue 23's structural mutations: pickles of random tuple/list nesting (depths to 100k, as
/// the 50 KB file that overflowed the stack) and D4RL files with ever more `infos` datasets.
/// Each is read or refused with a message naming the limit, never a crash, in bounded time.
#[test]
fn nested_pickles_and_many_dataset_files_are_read_or_refused_by_their_limits() {
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let (mut read, mut refused) = (0, 0);
    for case in 0..cases() / 10 {
        // PROTO 4, then opens and closes of tuples and lists, then STOP.
        let mut b = vec![0x80, 4];
        let depth = if case % 4 == 0 { rng.random_range(30..100_000) } else { rng.random_range(1..40) };
        for _ in 0..depth {
            match rng.random_range(0..4) {
                0 => b.push(b')'),           // EMPTY_TUPLE
                1 => b.extend([b')', 0x85]), // EMPTY_TUPLE, TUPLE1
                2 => b.push(b'('),           // MARK
                _ => b.push(b']'),           // EMPTY_LIST
            }
            if rng.random_bool(0.7) {
                b.push(0x85); // TUPLE1: one deeper
            }
        }
        b.push(b'.');
        match preflab::data::pickle::read_ndarray(&b) {
            Ok(_) => read += 1,
            Err(e) => {
                let m = e.to_string();
                assert!(!m.is_empty());
                refused += 1;
            }
        }
    }
    assert!(refused > 0);
    eprintln!("nested pickles: {read} read, {refused} refused with a message");
    let dir = tempfile::tempdir().unwrap();
    for k in [0usize, 256, 257, 3000] {
        // `k` datasets in `infos` in all (the maze's qpos, qvel and goal among them).
        let mut ds = small_dataset();
        let n = ds.len();
        let base = ds.infos.len() + usize::from(ds.qpos.is_some()) + usize::from(ds.qvel.is_some());
        for i in 0..k.saturating_sub(base) {
            ds.infos.insert(format!("x{i:05}"), preflab::data::Matrix::new(1, vec![0.5; n]));
        }
        let path = dir.path().join(format!("infos-{k}.hdf5"));
        preflab::data::d4rl::write(&ds, &path, preflab::data::d4rl::Precision::F32).unwrap();
        let t = std::time::Instant::now();
        let got = preflab::data::load(&path);
        assert!(t.elapsed() < std::time::Duration::from_secs(20), "{k} infos: {:?}", t.elapsed());
        match got {
            Ok(d) => assert!(k <= 256 && d.infos.len() + 2 >= k, "{k} infos read as {}", d.infos.len()),
            Err(e) => {
                let m = e.to_string();
                assert!(k > 256 && m.contains("more than the 256 preflab reads"), "{k}: {m}");
            }
        }
    }
}
