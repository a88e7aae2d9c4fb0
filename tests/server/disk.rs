//! A full disk (issue 37): the data folder on a small tmpfs, filled to the last byte. `next`
//! must refuse (503, nothing stored) or serve a lease the database really holds; before the
//! fix it answered a pair whose lease a failed autocommit had never stored, and every submit
//! then got 409. Once space is back the same annotator labels on. Needs root to mount a
//! tmpfs: elsewhere it says why and passes, under `CI=true` it fails.

use super::*;
use preflab::app::AppError;
use std::io::Write;

/// A tmpfs of `mib` MiB mounted on a fresh folder, unmounted when dropped.
struct Tmpfs(tempfile::TempDir);

impl Tmpfs {
    fn mount(mib: usize) -> Option<Tmpfs> {
        let dir = tempfile::tempdir().unwrap();
        let out = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={mib}m"), "tmpfs"])
            .arg(dir.path())
            .output();
        match out {
            Ok(o) if o.status.success() => Some(Tmpfs(dir)),
            other => {
                let why = match other {
                    Ok(o) => String::from_utf8_lossy(&o.stderr).trim().to_string(),
                    Err(e) => e.to_string(),
                };
                assert!(!common::under_ci(), "CI=true but a tmpfs cannot be mounted (run as root): {why}");
                eprintln!("SKIPPED the full-disk test: cannot mount a tmpfs ({why})");
                None
            }
        }
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg("-l").arg(self.0.path()).status();
    }
}

/// Fills the filesystem holding `dir` until a write fails; returns the filler's path.
fn fill(dir: &std::path::Path) -> std::path::PathBuf {
    let path = dir.join("filler");
    let mut f = std::fs::File::create(&path).unwrap();
    let chunk = vec![7u8; 64 * 1024];
    while f.write_all(&chunk).is_ok() {}
    let small = [7u8; 512];
    while f.write_all(&small).is_ok() {}
    while f.write_all(&small[..1]).is_ok() {}
    let _ = f.sync_all();
    path
}

#[tokio::test]
async fn on_a_full_disk_next_refuses_rather_than_serving_a_lease_it_did_not_store() {
    let Some(fs) = Tmpfs::mount(24) else { return };
    let dir = tempfile::tempdir_in(fs.0.path()).unwrap();
    let db = TestDb::sqlite_in(dir);
    let (app, pid) = app_with_project(&db, 40, 1, |_| {}).await;
    let w = annotator(&app, pid, "full").await;
    let filler = fill(fs.0.path());
    let mut refused = 0;
    let mut exclude = Vec::new();
    for _ in 0..20 {
        match app.next_pair(&w, pid, &exclude).await {
            Ok(next) => {
                let Some(p) = next.pair else { break };
                // Served: then the database holds the lease, seen on a fresh connection.
                let other = preflab::store::Store::connect(&db.url).await.unwrap();
                let lease = other.lease(p.lease_id).await;
                assert!(
                    lease.is_ok(),
                    "pair {} was served with lease {} that was never stored: {lease:?}",
                    p.pair_id,
                    p.lease_id
                );
                exclude.push(p.pair_id);
            }
            Err(AppError::Unavailable(m)) => {
                assert!(m.contains("disk is full"), "{m}");
                refused += 1;
            }
            Err(e) => panic!("a full disk must answer 503 (Unavailable), not {e:?}"),
        }
    }
    assert!(refused > 0, "the disk never filled: every lease was stored");
    // Space again: the annotator goes on, and the label is stored.
    std::fs::remove_file(filler).unwrap();
    let p = app.next_pair(&w, pid, &exclude).await.unwrap().pair.expect("a pair once space is back");
    let req = preflab::app::work::SubmitRequest {
        pair_id: p.pair_id,
        choice: preflab::store::Choice::Left,
        skip_reason: None,
        response_ms: 800,
        idempotency_key: "after-full".into(),
    };
    app.submit(&w, &req).await.unwrap();
    drop(app);
    drop(db);
    drop(fs);
}
