//! Label export: preflab's JSON Lines (one label a line, with annotator, shown order and
//! response time), CSV, and the Uni-RLHF pickle triple the Clean-Offline-RLHF trainer reads.
//! Practice labels are not crowd data and are left out.

use super::{App, AppError, AppResult};
use crate::data::labels::{Label, Segment};
use crate::store::LabelRow;

fn to_label(l: &LabelRow) -> Label {
    Label {
        a: Segment { start: l.a.0 as usize, len: l.a.1 as usize },
        b: Segment { start: l.b.0 as usize, len: l.b.1 as usize },
        y: l.y,
        skip: l.skip_reason.clone(),
        annotator: Some(format!("u{}", l.annotator_id)),
        teacher: None,
        shown: Some(l.shown),
        response_ms: Some(l.response_ms as u64),
    }
}

impl App {
    /// A project's crowd labels (query, gold and repeat pairs) as [`Label`]s.
    pub async fn export_labels(&self, project_id: i64) -> AppResult<Vec<(LabelRow, Label)>> {
        // The labels that count, as the API answers them (a missing project is a 404).
        let rows = self.project_labels(project_id).await?;
        Ok(rows
            .into_iter()
            .map(|l| {
                let label = to_label(&l);
                (l, label)
            })
            .collect())
    }

    /// JSON Lines: preflab's label file, plus `pair_id`, `kind`, `late`, `label_id` and who
    /// the annotator is (`annotator_external_id`, `annotator_invite`, where known).
    pub async fn export_jsonl(&self, project_id: i64) -> AppResult<String> {
        let people = self.people(project_id).await?;
        let mut out = String::new();
        for (row, l) in self.export_labels(project_id).await? {
            let mut v = serde_json::to_value(&l).map_err(|e| AppError::Internal(e.to_string()))?;
            let who = people.get(&row.annotator_id);
            v["annotator_external_id"] = who.and_then(|p| p.external_id.clone()).into();
            v["annotator_invite"] = who.and_then(|p| p.invite.clone()).into();
            v["pair_id"] = row.pair_id.into();
            v["kind"] = row.kind.as_str().into();
            v["late"] = row.late.into();
            v["label_id"] = row.id.into();
            v["created_ms"] = row.created_ms.into();
            out.push_str(&v.to_string());
            out.push('\n');
        }
        Ok(out)
    }

    /// CSV with a header row (the `csv` crate quotes; [`text_cell`] keeps formulas out).
    pub async fn export_csv(&self, project_id: i64) -> AppResult<String> {
        let people = self.people(project_id).await?;
        let mut w = csv::Writer::from_writer(Vec::new());
        let failed = |e: csv::Error| AppError::Internal(format!("writing the CSV: {e}"));
        w.write_record([
            "label_id",
            "pair_id",
            "kind",
            "annotator",
            "annotator_external_id",
            "annotator_invite",
            "a_start",
            "a_len",
            "b_start",
            "b_len",
            "y",
            "skip_reason",
            "shown",
            "response_ms",
            "late",
            "created_ms",
        ])
        .map_err(failed)?;
        for (row, l) in self.export_labels(project_id).await? {
            let who = people.get(&row.annotator_id);
            w.write_record([
                row.id.to_string(),
                row.pair_id.to_string(),
                row.kind.as_str().to_string(),
                text_cell(l.annotator.as_deref().unwrap_or("")),
                text_cell(who.and_then(|p| p.external_id.as_deref()).unwrap_or("")),
                text_cell(who.and_then(|p| p.invite.as_deref()).unwrap_or("")),
                l.a.start.to_string(),
                l.a.len.to_string(),
                l.b.start.to_string(),
                l.b.len.to_string(),
                l.y.map(|y| y.to_string()).unwrap_or_default(),
                text_cell(l.skip.as_deref().unwrap_or("")),
                row.shown.as_str().to_string(),
                row.response_ms.to_string(),
                (row.late as u8).to_string(),
                row.created_ms.to_string(),
            ])
            .map_err(failed)?;
        }
        let bytes = w.into_inner().map_err(|e| AppError::Internal(format!("writing the CSV: {e}")))?;
        String::from_utf8(bytes).map_err(|e| AppError::Internal(e.to_string()))
    }

    /// The Uni-RLHF triple (`human_label`, `indices_1`, `indices_2` pickles) of the query
    /// labels: `(file name, bytes)` for each. Skips are left out (the format has none).
    pub async fn export_uni_rlhf(&self, project_id: i64) -> AppResult<Vec<(String, Vec<u8>)>> {
        let project = self.store.project(project_id).await?;
        let dataset_id =
            project.dataset_id.ok_or_else(|| AppError::Conflict("project has no dataset yet".into()))?;
        let ds = self.dataset(dataset_id).await?;
        let labels: Vec<Label> = self.export_labels(project_id).await?.into_iter().map(|(_, l)| l).collect();
        if !labels.iter().any(|l| l.y.is_some()) {
            return Err(AppError::Conflict(format!(
                "project {project_id} has no answered query labels yet: the Uni-RLHF format holds \
                 answers only (skips are left out)"
            )));
        }
        let env = project.settings.env.clone().unwrap_or_else(|| "dataset".into());
        let dir = ExportDir::new(&self.config.data_dir)?;
        let summary = crate::data::uni_rlhf::export(&labels, &ds, &dir.0, "preflab", &env)?;
        let mut out = Vec::new();
        for p in [&summary.labels, &summary.indices_1, &summary.indices_2] {
            let bytes = std::fs::read(p).map_err(|e| AppError::Internal(e.to_string()))?;
            out.push((p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(), bytes));
        }
        Ok(out)
    }
}

/// A scratch folder for one export, deleted however the export ends.
struct ExportDir(std::path::PathBuf);

impl ExportDir {
    fn new(data_dir: &std::path::Path) -> AppResult<ExportDir> {
        let dir = data_dir.join("tmp").join(format!("export-{}", super::random_token()));
        std::fs::create_dir_all(&dir).map_err(|e| AppError::Internal(format!("{}: {e}", dir.display())))?;
        Ok(ExportDir(dir))
    }
}

impl Drop for ExportDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A text cell of the CSV export, neutralized when a spreadsheet would run it as a formula
/// (OWASP's rule: a cell starting with `=`, `+`, `-`, `@`, tab or CR gets a leading `'`).
/// Skip reasons and annotator ids are typed by annotators.
pub fn text_cell(s: &str) -> String {
    if s.starts_with(['=', '+', '-', '@', '\t', '\r']) { format!("'{s}") } else { s.to_string() }
}

#[cfg(test)]
mod tests {
    use super::text_cell;

    /// One CSV row of these cells, as the export writes it.
    fn row(cells: &[&str]) -> String {
        let mut w = csv::Writer::from_writer(Vec::new());
        w.write_record(cells.iter().map(|c| text_cell(c))).unwrap();
        String::from_utf8(w.into_inner().unwrap()).unwrap()
    }

    #[test]
    fn csv_cells_never_start_a_formula_and_quote_what_needs_it() {
        assert_eq!(row(&["too fast"]), "too fast\n");
        assert_eq!(
            row(&[r#"=HYPERLINK("http://evil.example","x")"#]),
            "\"'=HYPERLINK(\"\"http://evil.example\"\",\"\"x\"\")\"\n"
        );
        for bad in ["+1", "-1+2", "@SUM(A1)", "\tx", "\rx"] {
            let cell = row(&[bad]);
            assert!(cell.trim_start_matches('"').starts_with('\''), "{bad:?} → {cell}");
        }
        assert_eq!(row(&["a,b", "c"]), "\"a,b\",c\n");
        assert_eq!(row(&["line\nbreak"]), "\"line\nbreak\"\n");
        // Read back, every cell is what was written (after the formula guard).
        let text = row(&["a,b", "\"q\"", "=1"]);
        let mut r = csv::ReaderBuilder::new().has_headers(false).from_reader(text.as_bytes());
        let rec = r.records().next().unwrap().unwrap();
        assert_eq!(rec.iter().collect::<Vec<_>>(), ["a,b", "\"q\"", "'=1"]);
    }
}
