//! The run's home page (its state, data lineage, settings and config, live charts, every
//! evaluation, Evaluate and the downloads) and the comparison of runs by the settings that
//! differ between them.

use super::super::AppState;
use super::super::auth::Auth;
use super::super::error::HttpError;
use crate::app::UserRow;
use crate::app::run_home::{Comparison, EvalLine, RunHome, Score};
use crate::app::{Job, JobStatus, RewardVersionRow};
use askama::Template;
use askama_web::WebTemplate;
use axum::extract::{Path, RawQuery, State};
use axum::response::{IntoResponse, Response};

#[derive(Template, WebTemplate)]
#[template(path = "run.html")]
struct RunPage {
    user: UserRow,
    csrf: String,
    title: String,
    home: RunHome,
    /// What the charts read (id, job, spec), JSON in an attribute (askama escapes it).
    data: String,
}

/// Milliseconds since the epoch as `YYYY-MM-DD HH:MM UTC` (days to a civil date as in
/// Howard Hinnant's `civil_from_days`).
pub(super) fn utc_minute(ms: i64) -> String {
    let secs = ms.div_euclid(1000);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02} {:02}:{:02} UTC", rem / 3600, rem % 3600 / 60)
}

/// A score with its standard error, as every table shows it.
pub(super) fn score_text(score: Option<Score>) -> String {
    score.map_or("-".into(), |s| s.to_string())
}

impl RunPage {
    fn job(&self) -> Option<&Job> {
        self.home.view.job.as_ref()
    }
    fn active(&self) -> bool {
        self.job().is_some_and(|j| matches!(j.status, JobStatus::Queued | JobStatus::Running))
    }
    /// The run's state in words: its job's status, steps done of how many, and for a
    /// finished run its pace.
    fn state(&self) -> String {
        let Some(j) = self.job() else { return "no job".into() };
        let status = if j.status == JobStatus::Running && j.cancel_requested {
            "cancelling".to_string()
        } else {
            format!("{:?}", j.status).to_lowercase()
        };
        let p = j.progress.as_ref();
        let steps = p.and_then(|p| Some((p["done"].as_u64()?, p["total"].as_u64()?)));
        let mut s = match steps {
            Some((d, t)) => format!("{status} · {d}/{t} steps"),
            None => status,
        };
        if let Some(sum) = &self.home.view.summary
            && let (Some(train), Some(eval)) = (sum["train_seconds"].as_f64(), sum["eval_seconds"].as_f64())
        {
            s += &format!(" · {train:.1} s training, {eval:.1} s evaluating");
        }
        s
    }
    fn launched(&self) -> String {
        utc_minute(self.home.view.run.created_ms)
    }
    fn heldout(&self, v: &RewardVersionRow) -> String {
        let Some(a) = v.heldout_accuracy else { return "n/a (no held-out pairs)".into() };
        let n = v.heldout_pairs.max(0) as usize;
        let (lo, hi) = crate::learn::reward::accuracy_interval(a, n);
        format!("{:.0}% of {n} pairs (95% interval {:.0}–{:.0}%)", 100.0 * a, 100.0 * lo, 100.0 * hi)
    }
    fn opt(&self, v: &Option<u64>) -> String {
        v.map_or_else(|| "-".into(), |v| v.to_string())
    }
    fn score(&self, e: &EvalLine) -> String {
        score_text(e.score)
    }
}

/// `GET /runs/{id}`: the run's home.
pub async fn run_page(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
) -> Result<Response, HttpError> {
    let home = st.app.run_home(id).await.map_err(|e| HttpError::from(e).page())?;
    let r = &home.view.run;
    let title = format!("Run {}: {} ({})", r.id, r.name, r.algo);
    let data = serde_json::json!({"id": r.id, "job": home.view.job, "spec_json": r.spec_json}).to_string();
    Ok(RunPage { user: auth.user.clone(), csrf: auth.csrf.clone().unwrap_or_default(), title, home, data }
        .into_response())
}

#[derive(Template, WebTemplate)]
#[template(path = "compare.html")]
struct ComparePage {
    user: UserRow,
    csrf: String,
    project_id: i64,
    cmp: Comparison,
}

impl ComparePage {
    fn summary_score(&self, i: &usize, which: &str) -> String {
        let p = self.cmp.runs[*i].summary.as_ref().map(|s| &s[which]);
        score_text(p.and_then(Score::of))
    }
    /// The newest finished on-demand evaluation of run `i`.
    fn evaluated(&self, i: &usize) -> String {
        let newest = self.cmp.runs[*i].evaluations.iter().rev().find_map(|e| {
            let r: serde_json::Value = serde_json::from_str(e.report_json.as_deref()?).ok()?;
            Some((e, r))
        });
        match newest {
            None => "-".into(),
            Some((e, r)) => format!(
                "{} ({} episode{}, seed {})",
                score_text(Score::of(&r)),
                e.episodes,
                if e.episodes == 1 { "" } else { "s" },
                e.seed
            ),
        }
    }
}

/// `GET /projects/{id}/compare?run=A&run=B...`: runs side by side by what differs.
pub async fn compare_page(
    State(st): State<AppState>,
    auth: Auth,
    Path(id): Path<i64>,
    RawQuery(q): RawQuery,
) -> Result<Response, HttpError> {
    let mut ids = Vec::new();
    for (k, v) in url::form_urlencoded::parse(q.unwrap_or_default().as_bytes()) {
        if k != "run" {
            return Err(HttpError::bad_request(format!(
                "unknown query field {k:?} (expected run=ID, repeated)"
            ))
            .page());
        }
        let id: i64 =
            v.parse().map_err(|_| HttpError::bad_request(format!("run = {v:?} is not a run id")).page())?;
        if !ids.contains(&id) {
            ids.push(id);
        }
        if ids.len() > crate::app::run_home::MAX_COMPARED {
            break;
        }
    }
    let cmp = st.app.compare_runs(id, &ids).await.map_err(|e| HttpError::from(e).page())?;
    Ok(ComparePage {
        user: auth.user.clone(),
        csrf: auth.csrf.clone().unwrap_or_default(),
        project_id: id,
        cmp,
    }
    .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_read_as_utc_dates() {
        assert_eq!(utc_minute(0), "1970-01-01 00:00 UTC");
        // 2026-12-22 03:40:13 UTC (`date -d @1797910813`).
        assert_eq!(utc_minute(1_797_910_813_000), "2026-12-22 03:40 UTC");
        assert_eq!(utc_minute(951_782_400_000), "2000-02-29 00:00 UTC");
    }
}
