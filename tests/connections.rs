//! Issue 23, connections: a `preflab serve` child under half-sent request heads and a stalled
//! upload. The server holds at most `--max-connections` of them, cuts a head that does not
//! arrive within `--header-timeout-secs`, keeps answering whole requests, and a SIGTERM ends
//! it within `--shutdown-grace-secs` even while a request is still in flight.

mod common;

use common::app::{TestDb, serve};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Files the process holds open.
fn open_files(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd")).map_or(0, |d| d.count())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn half_sent_heads_are_capped_and_cut_and_a_shutdown_waits_only_its_grace() {
    let db = TestDb::sqlite();
    let store = preflab::store::Store::connect(&db.url).await.unwrap();
    let flags =
        ["--max-connections", "8", "--header-timeout-secs", "1", "--shutdown-grace-secs", "2", "--no-worker"];
    let (mut child, started) = serve(&db, &flags);
    let url = started["url"].as_str().unwrap().to_string();
    let addr = url.trim_start_matches("http://").to_string();
    let pid = child.id();
    let http = reqwest::Client::builder().timeout(Duration::from_secs(30)).build().unwrap();
    assert!(http.get(format!("{url}/healthz")).send().await.unwrap().status().is_success());
    tokio::time::sleep(Duration::from_millis(200)).await;
    let before = open_files(pid);

    // 40 clients send half a head and wait: the server takes 8 of them at a time.
    let mut held = Vec::new();
    for _ in 0..40 {
        let mut s = TcpStream::connect(&addr).await.unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n").await.unwrap();
        held.push(s);
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let extra = open_files(pid).saturating_sub(before);
    assert!(extra <= 8 + 2, "{extra} more files open for 40 half-sent heads under a cap of 8");
    // Each is cut after the head's time limit, so a whole request is answered meanwhile.
    let t0 = Instant::now();
    let r = http.get(format!("{url}/healthz")).send().await.unwrap();
    assert!(r.status().is_success());
    assert!(
        t0.elapsed() < Duration::from_secs(15),
        "/healthz took {:?} behind half-sent heads",
        t0.elapsed()
    );
    let mut first = held.remove(0);
    let mut buf = [0u8; 256];
    let cut = tokio::time::timeout(Duration::from_secs(10), first.read(&mut buf)).await;
    assert!(
        matches!(cut, Ok(Ok(0)) | Ok(Err(_)))
            || matches!(cut, Ok(Ok(n)) if buf[..n].starts_with(b"HTTP/1.1 408")),
        "a half-sent head was held open: {cut:?}"
    );
    drop(held);

    // A request in flight (an upload that stopped sending) does not hold a shutdown past its
    // grace: SIGTERM, and the process is gone within a few seconds.
    let rita = store.create_user("rita", preflab::store::Role::Researcher, None).await.unwrap();
    let (token, csrf) = (preflab::app::random_token(), preflab::app::random_token());
    store.create_session(&preflab::app::token_hash(&token), rita.id, &csrf, 3_600_000).await.unwrap();
    let b = "Bb";
    let head = format!(
        "--{b}\r\nContent-Disposition: form-data; name=\"csrf\"\r\n\r\n{csrf}\r\n--{b}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"x.hdf5\"\r\n\r\n"
    );
    let mut up = TcpStream::connect(&addr).await.unwrap();
    let request = format!(
        "POST /projects/upload HTTP/1.1\r\nHost: {addr}\r\nCookie: preflab_session={token}\r\n\
         Content-Type: multipart/form-data; boundary={b}\r\nContent-Length: 100000000\r\n\r\n"
    );
    up.write_all(request.as_bytes()).await.unwrap();
    up.write_all(head.as_bytes()).await.unwrap();
    up.write_all(b"\x89HDF\r\n\x1a\n").await.unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let t0 = Instant::now();
    // SAFETY: kill sends a signal to the child's pid; no memory is involved.
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGTERM) }, 0);
    let exited = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break Some(status);
        }
        if t0.elapsed() > Duration::from_secs(20) {
            break None;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let took = t0.elapsed();
    if exited.is_none() {
        let _ = child.kill();
    }
    assert!(exited.is_some(), "the server did not stop within 20 s of SIGTERM while an upload was in flight");
    assert!(took < Duration::from_secs(8), "the shutdown took {took:?} with a 2 s grace");
    eprintln!("connections: 40 half-sent heads held {extra} files (cap 8); SIGTERM to exit {took:?}");
}
