//! A JSON API client for the tests that drive `preflab serve` over HTTP with a bearer token.
#![allow(dead_code)]

use serde_json::Value;
use std::time::{Duration, Instant};

/// A multipart/form-data body: `(field, file name, bytes)` parts.
pub fn multipart(parts: &[(&str, Option<&str>, &[u8])]) -> (String, Vec<u8>) {
    let boundary = format!("preflab-{}", preflab::app::random_token());
    let mut body = Vec::new();
    for (field, file, bytes) in parts {
        body.extend(format!("--{boundary}\r\nContent-Disposition: form-data; name=\"{field}\"").as_bytes());
        if let Some(f) = file {
            body.extend(format!("; filename=\"{f}\"\r\nContent-Type: application/octet-stream").as_bytes());
        }
        body.extend(b"\r\n\r\n");
        body.extend(*bytes);
        body.extend(b"\r\n");
    }
    body.extend(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// The API as one user.
pub struct Api {
    pub http: reqwest::Client,
    pub url: String,
    pub token: String,
}

impl Api {
    pub async fn call(&self, method: reqwest::Method, path: &str, body: Option<Value>) -> (u16, Value) {
        let mut req = self.http.request(method, format!("{}{path}", self.url)).bearer_auth(&self.token);
        if let Some(b) = body {
            req = req.json(&b);
        }
        let r = req.send().await.unwrap_or_else(|e| panic!("{path}: {e}"));
        let status = r.status().as_u16();
        let text = r.text().await.unwrap();
        (status, serde_json::from_str(&text).unwrap_or(Value::String(text)))
    }

    pub async fn get(&self, path: &str) -> Value {
        let (s, v) = self.call(reqwest::Method::GET, path, None).await;
        assert_eq!(s, 200, "GET {path}: {v}");
        v
    }

    pub async fn post(&self, path: &str, body: Value) -> Value {
        let (s, v) = self.call(reqwest::Method::POST, path, Some(body)).await;
        assert_eq!(s, 200, "POST {path}: {v}");
        v
    }

    pub async fn bytes(&self, path: &str) -> (reqwest::header::HeaderMap, Vec<u8>) {
        let r = self.http.get(format!("{}{path}", self.url)).bearer_auth(&self.token).send().await.unwrap();
        assert_eq!(r.status(), 200, "GET {path}");
        let headers = r.headers().clone();
        (headers, r.bytes().await.unwrap().to_vec())
    }

    /// Waits for a job to end; returns it.
    pub async fn wait_job(&self, id: i64, limit: Duration) -> Value {
        let t0 = Instant::now();
        loop {
            let j = self.get(&format!("/api/v1/jobs/{id}")).await;
            if ["done", "failed", "cancelled"].contains(&j["status"].as_str().unwrap()) {
                return j;
            }
            assert!(t0.elapsed() < limit, "job {id} still {} after {limit:?}: {j}", j["status"]);
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }

    pub async fn wait_done(&self, id: i64, limit: Duration) -> Value {
        let j = self.wait_job(id, limit).await;
        assert_eq!(j["status"], "done", "job {id}: {j}");
        j
    }
    /// A multipart POST; the response's status, final URL and body.
    pub async fn form(&self, path: &str, parts: &[(&str, Option<&str>, &[u8])]) -> (u16, String, String) {
        let (ct, body) = multipart(parts);
        let r = self
            .http
            .post(format!("{}{path}", self.url))
            .bearer_auth(&self.token)
            .header("content-type", ct)
            .header("origin", &self.url)
            .body(body)
            .send()
            .await
            .unwrap();
        let (s, u) = (r.status().as_u16(), r.url().to_string());
        (s, u, r.text().await.unwrap())
    }

    /// Waits until every job of project `pid` has ended well.
    pub async fn settle(&self, pid: i64, limit: Duration) {
        let t0 = Instant::now();
        loop {
            let jobs = self.get(&format!("/api/v1/projects/{pid}/jobs")).await;
            let jobs = jobs.as_array().unwrap();
            assert!(!jobs.iter().any(|j| j["status"] == "failed"), "{jobs:#?}");
            if jobs.iter().all(|j| ["done", "cancelled"].contains(&j["status"].as_str().unwrap())) {
                return;
            }
            assert!(t0.elapsed() < limit, "jobs still running: {jobs:#?}");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
}
