//! Throwaway PostgreSQL databases (for `preflab bench serve` and the tests) and the bare-client
//! reference of the load bench: the SQL they need, kept here with the rest.

use super::{Result, Store, StoreError};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Creates a fresh database named `prefix_<random>` on the server of `admin_url` (a
/// `postgres://.../db` URL it can connect to); returns `(url of the new database, its name)`.
pub async fn create_pg_database(admin_url: &str, prefix: &str) -> Result<(String, String)> {
    sqlx::any::install_default_drivers();
    let pool = sqlx::AnyPool::connect(admin_url).await?;
    let name = format!("{prefix}_{}_{:08x}", std::process::id(), rand::random::<u32>());
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}"))).execute(&pool).await?;
    pool.close().await;
    let base = admin_url
        .rsplit_once('/')
        .map(|(b, _)| b.to_string())
        .ok_or_else(|| StoreError::Invalid(format!("{admin_url:?} names no database")))?;
    Ok((format!("{base}/{name}"), name))
}

/// Drops a database made by [`create_pg_database`] (connections to it are ended).
pub async fn drop_pg_database(admin_url: &str, name: &str) -> Result<()> {
    sqlx::any::install_default_drivers();
    let pool = sqlx::AnyPool::connect(admin_url).await?;
    sqlx::query(sqlx::AssertSqlSafe(format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)")))
        .execute(&pool)
        .await?;
    pool.close().await;
    Ok(())
}

impl Store {
    /// The load bench's reference: `clients` concurrent clients, each inserting one row per
    /// transaction into a table shaped like `labels` (same constraints), on this store's
    /// multi-connection pool with its durability settings (a plain sqlx client, without the
    /// app's single SQLite writer), for `run`. Returns each insert's latency in ms.
    pub async fn bare_label_inserts(&self, clients: usize, run: Duration) -> Result<Vec<f64>> {
        sqlx::query(
            "CREATE TABLE bench_labels (id BIGINT NOT NULL, pair_id BIGINT NOT NULL, annotator_id BIGINT NOT NULL, \
             y DOUBLE PRECISION, shown TEXT NOT NULL, response_ms BIGINT NOT NULL, idempotency_key TEXT NOT NULL, \
             created_ms BIGINT NOT NULL, UNIQUE (pair_id, annotator_id), UNIQUE (annotator_id, idempotency_key))",
        )
        .execute(self.write_pool())
        .await?;
        let store = Arc::new(self.clone());
        let t0 = Instant::now();
        let mut tasks = Vec::new();
        for i in 0..clients as i64 {
            let store = store.clone();
            tasks.push(tokio::spawn(async move {
                let mut ms = Vec::new();
                let mut k = 0i64;
                while t0.elapsed() < run {
                    k += 1;
                    let s = Instant::now();
                    let r = sqlx::query(
                        "INSERT INTO bench_labels (id, pair_id, annotator_id, y, shown, response_ms, idempotency_key, created_ms) \
                         VALUES ($1, $2, $3, 0.5, 'a_left', 1000, $4, 0)",
                    )
                    .bind(i * 1_000_000 + k)
                    .bind(k)
                    .bind(i)
                    .bind(format!("{i}-{k}"))
                    .execute(&store.pool)
                    .await;
                    if r.is_ok() {
                        ms.push(s.elapsed().as_secs_f64() * 1e3);
                    }
                }
                ms
            }));
        }
        let mut all = Vec::new();
        for t in tasks {
            all.extend(t.await.map_err(|e| StoreError::Invalid(format!("bench client: {e}")))?);
        }
        Ok(all)
    }
}
