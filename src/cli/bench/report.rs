//! `preflab bench report`: the tables and learning-curve plots of the committed results,
//! built from the records alone ([`super::results`]): a cell is a (suite, protocol, steps,
//! dataset, method) with the newest configuration's seeds, mean and standard error; DTR is
//! compared with each baseline by the difference of means and its standard error.

use super::results::{RunRecord, hash_inputs, identity, load_all, slug, staleness};
use super::stats;
use crate::cli::print_json;
use anyhow::{Context, bail};
use serde::Serialize;
use serde_json::Value;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Arguments of `preflab bench report`.
#[derive(Debug, clap::Args)]
pub struct ReportArgs {
    /// The results folder.
    #[arg(long, default_value = "results")]
    results: PathBuf,
    /// Write the learning-curve plots (one SVG per suite and dataset) into this folder.
    #[arg(long)]
    plots: Option<PathBuf>,
    /// Replace the block between `<!-- results:begin -->` and `<!-- results:end -->` in
    /// this file with the tables.
    #[arg(long)]
    readme: Option<PathBuf>,
    /// Print one JSON object instead of Markdown.
    #[arg(long)]
    json: bool,
    /// Count stale records in the cells too (to look at the tables they made; the README's
    /// block never does).
    #[arg(long)]
    include_stale: bool,
}

/// The records of one cell of a table: same suite, protocol, steps, dataset and method, one
/// configuration (the newest of those recorded), one record per seed.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    /// Table's suite.
    pub suite: String,
    /// `test` (the table) or `validation` (the tuning sweep).
    pub split: String,
    /// `steps` or `wallclock`.
    pub protocol: String,
    /// Steps of the table's DTR runs (the table's budget).
    pub steps: usize,
    /// Row.
    pub dataset: String,
    /// Column.
    pub method: String,
    /// The configuration shown: [`config_key`] of its records.
    pub config_hash: String,
    /// Seeds recorded, ascending.
    pub seeds: Vec<u64>,
    /// Each seed's final score.
    pub scores: Vec<f64>,
    /// Mean over seeds.
    pub mean: f64,
    /// Standard error over seeds (sample std / √seeds), `None` for one seed.
    pub se: Option<f64>,
    /// Mean over seeds of each run's own evaluation standard error.
    pub eval_se: Option<f64>,
    /// Episodes of each final evaluation.
    pub episodes: usize,
    /// Mean training seconds per run.
    pub train_seconds: f64,
    /// Records of other configurations of this cell (older defaults).
    pub superseded: usize,
    /// Mean curve over seeds: (step, score).
    pub curve: Vec<(usize, f64)>,
    /// The setting the validation split chose for it (`eta_max=0.25`), if any.
    pub tuned: Option<String>,
    /// The mean's 95% bootstrap interval over seeds ([`stats::mean_interval`]).
    pub interval: Option<stats::Interval>,
}

/// The order of the table's columns.
pub const METHOD_ORDER: [&str; 11] = [
    "Pb-IQL",
    "Pb-TD3BC",
    "Pb-IQL EN",
    "Pb-TD3BC EN",
    "Pb-DT",
    "DTR",
    "DTR softmax",
    "DTR eta=0",
    "DTR const eta",
    "DTR w/o EN",
    "DTR oracle r",
];

fn mean_se(x: &[f64]) -> (f64, Option<f64>) {
    let mean = x.iter().sum::<f64>() / x.len().max(1) as f64;
    (mean, crate::learn::evaluate::standard_error(x))
}

/// The configuration of a record with its seed left out (the seeds of one configuration are
/// one cell): the hash of its inputs with the command's `--seed` value, the config's `seed`
/// and a top-level `seed` (`scripts/authors_peer.py`'s records) blanked.
pub fn config_key(r: &RunRecord) -> String {
    let mut inputs = identity(&r.inputs);
    if let Some(top) = inputs.as_object_mut() {
        top.remove("seed");
    }
    if let Some(cmd) = inputs.get_mut("command").and_then(Value::as_array_mut) {
        for i in 1..cmd.len() {
            if cmd[i - 1] == "--seed" {
                cmd[i] = Value::Null;
            }
        }
    }
    if let Some(config) = inputs.get_mut("config").and_then(Value::as_object_mut) {
        config.remove("seed");
    }
    hash_inputs(&inputs)
}

/// The cells of the records: grouped by (suite, protocol, table steps, dataset, method), the
/// newest configuration of each.
pub fn cells(records: &[RunRecord]) -> Vec<Cell> {
    // A table's budget is its DTR-family steps; baselines may train longer (--baseline-steps),
    // so the table key of a record is the `table_steps` its inputs name, else its own steps.
    let table_steps = |r: &RunRecord| r.inputs["table_steps"].as_u64().map_or(r.steps, |s| s as usize);
    // (suite, split, protocol, table steps, dataset, method) -> config hash -> its records.
    type Key = (String, String, String, usize, String, String);
    let split = |r: &RunRecord| r.inputs["split"].as_str().unwrap_or("test").to_string();
    let mut groups: BTreeMap<Key, BTreeMap<String, Vec<&RunRecord>>> = BTreeMap::new();
    for r in records {
        groups
            .entry((
                r.suite.clone(),
                split(r),
                r.protocol.clone(),
                table_steps(r),
                r.dataset.clone(),
                r.method.clone(),
            ))
            .or_default()
            .entry(config_key(r))
            .or_default()
            .push(r);
    }
    let mut out = Vec::new();
    for ((suite, split, protocol, steps, dataset, method), by_hash) in groups {
        let newest = |rs: &Vec<&RunRecord>| rs.iter().map(|r| r.finished_unix).max().unwrap_or(0);
        let Some((hash, rs)) = by_hash.iter().max_by_key(|(_, rs)| newest(rs)) else { continue };
        let mut rs: Vec<&RunRecord> = rs.clone();
        rs.sort_by_key(|r| r.seed);
        rs.dedup_by_key(|r| r.seed);
        let scores: Vec<f64> = rs.iter().map(|r| r.final_eval.score).collect();
        let (mean, se) = mean_se(&scores);
        let eval_ses: Vec<f64> = rs.iter().filter_map(|r| r.final_eval.se).collect();
        let eval_se = (!eval_ses.is_empty()).then(|| eval_ses.iter().sum::<f64>() / eval_ses.len() as f64);
        let points = rs.iter().map(|r| r.curve.len()).min().unwrap_or(0);
        let curve = (0..points)
            .map(|i| {
                (rs[0].curve[i].step, rs.iter().map(|r| r.curve[i].score).sum::<f64>() / rs.len() as f64)
            })
            .collect();
        let tuned = rs.first().and_then(|r| r.inputs["tuned"].as_str()).map(String::from);
        let interval = stats::mean_interval(&scores, 0);
        out.push(Cell {
            suite,
            split,
            protocol,
            steps,
            dataset,
            method,
            config_hash: hash.clone(),
            seeds: rs.iter().map(|r| r.seed).collect(),
            scores,
            mean,
            se,
            eval_se,
            episodes: rs.first().map_or(0, |r| r.final_eval.episodes),
            train_seconds: rs.iter().map(|r| r.train_seconds).sum::<f64>() / rs.len().max(1) as f64,
            superseded: by_hash.iter().filter(|(h, _)| *h != hash).map(|(_, v)| v.len()).sum(),
            curve,
            tuned,
            interval,
        });
    }
    out
}

fn fmt_cell(c: Option<&Cell>) -> String {
    let Some(c) = c else { return "—".into() };
    let tuned = c.tuned.as_ref().map_or(String::new(), |t| format!(" · {t}"));
    match (c.se, c.interval) {
        (Some(se), Some(i)) => {
            format!("{:.1} ± {:.1} [{:.1}, {:.1}] ({}){tuned}", c.mean, se, i.lo, i.hi, c.seeds.len())
        }
        (Some(se), None) => format!("{:.1} ± {:.1} ({}){tuned}", c.mean, se, c.seeds.len()),
        _ => format!("{:.1} ({}){tuned}", c.mean, c.seeds.len()),
    }
}

/// The table across its datasets, rliable's way: each method's IQM and DTR against it.
#[derive(Debug, Clone, Serialize)]
pub struct Aggregate {
    /// The datasets every method below has a cell on.
    pub datasets: Vec<String>,
    /// Runs per cell taken (the fewest any cell holds; the lowest seeds of each).
    pub runs: usize,
    /// (method, its IQM with interval, DTR − it in IQM, P(DTR > it)); DTR's own row has no
    /// comparison.
    pub methods: Vec<(String, stats::Interval, Option<stats::Interval>, Option<stats::Interval>)>,
    /// The score matrices the numbers come from: method → per dataset its runs.
    pub scores: BTreeMap<String, Vec<Vec<f64>>>,
}

/// The baselines every aggregate holds beside DTR.
const AGGREGATE_CORE: [&str; 4] = ["DTR", "Pb-DT", "Pb-IQL", "Pb-TD3BC"];

/// The aggregate of one table's cells: over the datasets where DTR and the three baselines
/// all have cells, every method with a cell on each of them, `runs` the fewest seeds of those
/// cells. `None` without such a dataset.
pub fn aggregate(here: &[&Cell]) -> Option<Aggregate> {
    let has = |d: &str, m: &str| here.iter().any(|c| c.dataset == d && c.method == m);
    let mut datasets: Vec<String> = here.iter().map(|c| c.dataset.clone()).collect();
    datasets.sort();
    datasets.dedup();
    datasets.retain(|d| AGGREGATE_CORE.iter().all(|m| has(d, m)));
    if datasets.is_empty() {
        return None;
    }
    let mut methods: Vec<String> = here.iter().map(|c| c.method.clone()).collect();
    methods.sort_by_key(|m| (METHOD_ORDER.iter().position(|x| x == m).unwrap_or(usize::MAX), m.clone()));
    methods.dedup();
    methods.retain(|m| datasets.iter().all(|d| has(d, m)));
    let cell = |d: &str, m: &str| here.iter().find(|c| c.dataset == d && c.method == m).expect("checked");
    let runs = datasets.iter().flat_map(|d| methods.iter().map(|m| cell(d, m).scores.len())).min()?;
    let scores: BTreeMap<String, Vec<Vec<f64>>> = methods
        .iter()
        .map(|m| (m.clone(), datasets.iter().map(|d| cell(d, m).scores[..runs].to_vec()).collect()))
        .collect();
    let dtr = &scores["DTR"];
    let rows = methods
        .iter()
        .filter_map(|m| {
            let own = stats::iqm_interval(&scores[m], 0)?;
            let vs = (m != "DTR").then(|| {
                (
                    stats::iqm_difference_interval(dtr, &scores[m], 1),
                    stats::probability_of_improvement_interval(dtr, &scores[m], 2),
                )
            });
            let (diff, p) = vs.unwrap_or((None, None));
            Some((m.clone(), own, diff, p))
        })
        .collect();
    Some(Aggregate { datasets, runs, methods: rows, scores })
}

fn aggregate_text(a: &Aggregate) -> String {
    let mut out = String::new();
    let f = |i: &stats::Interval, digits: usize| {
        format!("{:.*} [{:.*}, {:.*}]", digits, i.point, digits, i.lo, digits, i.hi)
    };
    let _ = writeln!(
        out,
        "Across the {} datasets where DTR, Pb-DT, Pb-IQL and Pb-TD3BC all have cells ({}; the first {} seeds of each \
         cell): the interquartile mean of every run's score, DTR's IQM minus each method's, and the probability that a \
         DTR run beats a run of that method on the same dataset, each with its 95% stratified bootstrap interval \
         (rliable's estimators, {} replicates):",
        a.datasets.len(),
        a.datasets.join(", "),
        a.runs,
        stats::REPS
    );
    let _ = writeln!(out);
    let _ = writeln!(out, "| method | IQM | DTR − method (IQM) | P(DTR > method) |");
    let _ = writeln!(out, "|---|---|---|---|");
    for (m, iqm, diff, p) in &a.methods {
        let (diff, p) = (diff.map_or("—".into(), |d| f(&d, 1)), p.map_or("—".into(), |p| f(&p, 2)));
        let _ = writeln!(out, "| {m} | {} | {diff} | {p} |", f(iqm, 1));
    }
    let _ = writeln!(out);
    out
}

/// `a` − `b` on one dataset: the difference of means over seeds, its standard error, Welch's
/// test, and the verdict within its family ([`comparisons`]).
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// Row.
    pub dataset: String,
    /// Minuend's column.
    pub a: String,
    /// Subtrahend's column.
    pub b: String,
    /// mean(a) − mean(b).
    pub diff: f64,
    /// Its standard error (√(se_a² + se_b²)), `None` with one seed on a side.
    pub se: Option<f64>,
    /// Welch's test, `None` with one seed on a side.
    pub welch: Option<stats::Welch>,
    /// `above` / `below` (p < 0.05 after Holm's correction over the family), `above before
    /// Holm` / `below before Holm` (only the uncorrected p is), `not separated`, `one seed`.
    pub verdict: String,
}

/// `subject` against each of `others` on every dataset where both cells exist, one family:
/// Welch's two-sided p of each, Holm's step-down correction at 5% over all of them.
pub fn comparisons(
    find: &dyn Fn(&str, &str) -> Option<Cell>,
    datasets: &[&str],
    subject: &str,
    others: &[&str],
) -> Vec<Comparison> {
    let mut out = Vec::new();
    for d in datasets {
        let Some(a) = find(d, subject) else { continue };
        for other in others {
            let Some(b) = find(d, other) else { continue };
            let se = match (a.se, b.se) {
                (Some(x), Some(y)) => Some((x * x + y * y).sqrt()),
                _ => None,
            };
            out.push(Comparison {
                dataset: d.to_string(),
                a: subject.to_string(),
                b: other.to_string(),
                diff: a.mean - b.mean,
                se,
                welch: stats::welch(&a.scores, &b.scores),
                verdict: String::new(),
            });
        }
    }
    let tested: Vec<usize> = (0..out.len()).filter(|&i| out[i].welch.is_some()).collect();
    let p: Vec<f64> = tested.iter().map(|&i| out[i].welch.map_or(1.0, |w| w.p)).collect();
    let holds = stats::holm(&p, 0.05);
    for c in out.iter_mut() {
        c.verdict = "one seed".into();
    }
    for (k, &i) in tested.iter().enumerate() {
        let c = &mut out[i];
        let side = if c.diff > 0.0 { "above" } else { "below" };
        c.verdict = if holds[k] {
            side.to_string()
        } else if p[k] < 0.05 {
            format!("{side} before Holm")
        } else {
            "not separated".into()
        };
    }
    out
}

/// The Markdown tables of the cells.
pub fn markdown(cells: &[Cell]) -> String {
    let mut out = String::new();
    let mut tables: Vec<(String, String, String, usize)> =
        cells.iter().map(|c| (c.suite.clone(), c.split.clone(), c.protocol.clone(), c.steps)).collect();
    tables.dedup();
    tables.sort();
    tables.dedup();
    // The table (test split) first, then the tuning sweep that chose its settings.
    tables.sort_by_key(|t| (t.1 != "test", t.clone()));
    for (suite, split, protocol, steps) in tables {
        let here: Vec<&Cell> = cells
            .iter()
            .filter(|c| c.suite == suite && c.split == split && c.protocol == protocol && c.steps == steps)
            .collect();
        // The known methods in table order, then variants (`DTR+tau=0.005`) by name.
        let mut methods: Vec<&str> =
            METHOD_ORDER.iter().copied().filter(|m| here.iter().any(|c| c.method == *m)).collect();
        let mut variants: Vec<&str> =
            here.iter().map(|c| c.method.as_str()).filter(|m| !METHOD_ORDER.contains(m)).collect();
        variants.sort();
        variants.dedup();
        methods.extend(variants);
        let mut datasets: Vec<&str> = here.iter().map(|c| c.dataset.as_str()).collect();
        datasets.sort();
        datasets.dedup();
        let episodes: Vec<usize> = here.iter().map(|c| c.episodes).collect();
        let (lo, hi) = (episodes.iter().min().unwrap_or(&0), episodes.iter().max().unwrap_or(&0));
        let eps = if lo == hi { format!("{lo}") } else { format!("{lo}-{hi}") };
        let what = if split == "validation" {
            " The validation split (its own pipeline seeds and episodes), each learner over its grid: \
             the test split's runs take the value with the best mean here."
        } else {
            " Each seed is the whole pipeline's (dataset, labels, reward and policy); a setting after · \
             is the one the validation split chose for that dataset."
        };
        let _ = writeln!(
            out,
            "**{suite}, {split} split, {protocol} protocol, {steps} steps.** Final normalized score of the last policy \
             on {eps} fresh episodes: mean ± standard error over seeds [95% bootstrap interval over seeds] (seeds).{what}"
        );
        let _ = writeln!(out);
        let _ = writeln!(out, "| dataset | {} |", methods.join(" | "));
        let _ = writeln!(out, "|---|{}", "---|".repeat(methods.len()));
        let find = |d: &str, m: &str| here.iter().copied().find(|c| c.dataset == d && c.method == m);
        for d in &datasets {
            let row: Vec<String> = methods.iter().map(|m| fmt_cell(find(d, m))).collect();
            let _ = writeln!(out, "| {d} | {} |", row.join(" | "));
        }
        let _ = writeln!(out);
        // Three comparisons, each only where both cells exist: DTR against the baselines,
        // DTR against each of its ablations (what the removed part was worth), and preflab's
        // DTR against the authors' code on the same inputs (suite `peer`).
        // The ablations are the DTR variants of the table's known columns.
        let ablations: Vec<&str> = METHOD_ORDER.iter().copied().filter(|m| m.starts_with("DTR ")).collect();
        let sections: [(&str, &str, &[&str]); 3] = [
            ("DTR", "DTR against each baseline", &["Pb-DT", "Pb-TD3BC", "Pb-IQL"]),
            (
                "DTR",
                "What each part of DTR is worth: DTR against each ablation, so a positive difference is what the part removed adds",
                &ablations,
            ),
            (
                "DTR preflab",
                "preflab's DTR against the authors' code, same data, labels and evaluator",
                &["DTR authors"],
            ),
        ];
        if let Some(a) = aggregate(&here) {
            out.push_str(&aggregate_text(&a));
        }
        let find_owned = |d: &str, m: &str| find(d, m).cloned();
        for (subject, title, others) in sections {
            let family = comparisons(&find_owned, &datasets, subject, others);
            let lines: Vec<String> = family
                .iter()
                .map(|c| {
                    let se = c.se.map_or(String::new(), |s| format!(" ± {s:.1}"));
                    let p = c.welch.map_or(String::new(), |w| format!("Welch p = {:.3}; ", w.p));
                    format!("{}: {} − {} = {:+.1}{se} ({p}{})", c.dataset, c.a, c.b, c.diff, c.verdict)
                })
                .collect();
            if lines.is_empty() {
                continue;
            }
            let _ = writeln!(
                out,
                "{title} (difference of means ± its standard error, Welch's two-sided test; \"above\" or \"below\" when \
                 p < 0.05 after Holm's correction over the {} comparisons of this list):",
                lines.len()
            );
            let _ = writeln!(out);
            for l in lines {
                let _ = writeln!(out, "- {l}");
            }
            let _ = writeln!(out);
        }
        let cost: Vec<String> = methods
            .iter()
            .filter_map(|m| {
                let xs: Vec<f64> = here.iter().filter(|c| c.method == *m).map(|c| c.train_seconds).collect();
                (!xs.is_empty()).then(|| format!("{m} {:.0} s", xs.iter().sum::<f64>() / xs.len() as f64))
            })
            .collect();
        let _ = writeln!(out, "Mean training seconds per run (evaluations left out): {}.", cost.join(", "));
        let superseded: usize = here.iter().map(|c| c.superseded).sum();
        if superseded > 0 {
            let (n, are) = if superseded == 1 { ("record", "is") } else { ("records", "are") };
            let _ = writeln!(
                out,
                "{superseded} {n} of older configurations of these cells {are} kept and not shown."
            );
        }
        let _ = writeln!(out);
    }
    out
}

/// One SVG per (suite, protocol, steps, dataset): every method's mean learning curve.
pub fn plots(cells: &[Cell], dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
    let mut keys: Vec<(String, String, usize, String)> = cells
        .iter()
        .filter(|c| c.split == "test")
        .map(|c| (c.suite.clone(), c.protocol.clone(), c.steps, c.dataset.clone()))
        .collect();
    keys.sort();
    keys.dedup();
    let colors =
        ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22"];
    let mut written = Vec::new();
    for (suite, protocol, steps, dataset) in keys {
        let here: Vec<&Cell> = cells
            .iter()
            .filter(|c| {
                c.suite == suite
                    && c.split == "test"
                    && c.protocol == protocol
                    && c.steps == steps
                    && c.dataset == dataset
            })
            .filter(|c| !c.curve.is_empty())
            .collect();
        if here.is_empty() {
            continue;
        }
        let (w, h, l, r, t, b) = (640.0, 360.0, 50.0, 150.0, 30.0, 40.0);
        let xmax = here.iter().flat_map(|c| c.curve.iter().map(|p| p.0)).max().unwrap_or(1).max(1) as f64;
        let ys: Vec<f64> = here.iter().flat_map(|c| c.curve.iter().map(|p| p.1)).collect();
        let (mut ymin, mut ymax) = ys.iter().fold((0f64, 100f64), |(a, b), y| (a.min(*y), b.max(*y)));
        ymin = (ymin / 10.0).floor() * 10.0;
        ymax = (ymax / 10.0).ceil() * 10.0;
        let px = |x: f64| l + (w - l - r) * x / xmax;
        let py = |y: f64| t + (h - t - b) * (1.0 - (y - ymin) / (ymax - ymin).max(1e-9));
        let mut svg = format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n\
             <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
             <text x=\"{l}\" y=\"18\" font-size=\"14\">{dataset}: normalized score during training (mean over seeds)</text>\n"
        );
        for k in 0..=4 {
            let y = ymin + (ymax - ymin) * k as f64 / 4.0;
            let _ = writeln!(
                svg,
                "<line x1=\"{l}\" x2=\"{}\" y1=\"{py:.1}\" y2=\"{py:.1}\" stroke=\"#ddd\"/><text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{y:.0}</text>",
                w - r,
                l - 4.0,
                py(y) + 4.0,
                py = py(y)
            );
        }
        let _ = writeln!(
            svg,
            "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">gradient steps (0 to {xmax:.0})</text>",
            (l + w - r) / 2.0,
            h - 10.0
        );
        for (i, c) in here.iter().enumerate() {
            let color = colors[METHOD_ORDER.iter().position(|m| *m == c.method).unwrap_or(i) % colors.len()];
            let pts: Vec<String> =
                c.curve.iter().map(|(x, y)| format!("{:.1},{:.1}", px(*x as f64), py(*y))).collect();
            let _ = writeln!(
                svg,
                "<polyline fill=\"none\" stroke=\"{color}\" stroke-width=\"2\" points=\"{}\"/>",
                pts.join(" ")
            );
            let ly = t + 16.0 * i as f64 + 10.0;
            let _ = writeln!(
                svg,
                "<line x1=\"{}\" x2=\"{}\" y1=\"{ly}\" y2=\"{ly}\" stroke=\"{color}\" stroke-width=\"2\"/><text x=\"{}\" y=\"{}\">{} ({})</text>",
                w - r + 10.0,
                w - r + 30.0,
                w - r + 34.0,
                ly + 4.0,
                c.method,
                c.seeds.len()
            );
        }
        svg.push_str("</svg>\n");
        let path = dir.join(format!("{suite}-{protocol}-{steps}-{}.svg", slug(&dataset)));
        std::fs::write(&path, svg).with_context(|| path.display().to_string())?;
        written.push(path);
    }
    Ok(written)
}

/// A cell's key: (suite, split, table steps, dataset, method).
type CellKey = (String, String, usize, String, String);

/// A cell's stale records: its key's parts and the seed of each record.
pub type StaleCell = (String, String, usize, String, String, Vec<u64>);

/// The records that count toward no cell ([`staleness`]), grouped by reason and then by cell.
pub fn stale_cells(records: &[RunRecord]) -> Vec<(String, Vec<StaleCell>)> {
    let mut by_reason: BTreeMap<String, BTreeMap<CellKey, Vec<u64>>> = BTreeMap::new();
    for r in records {
        let Some(why) = staleness(r) else { continue };
        let split = r.inputs["split"].as_str().unwrap_or("test").to_string();
        let steps = r.inputs["table_steps"].as_u64().map_or(r.steps, |s| s as usize);
        by_reason
            .entry(why)
            .or_default()
            .entry((r.suite.clone(), split, steps, r.dataset.clone(), r.method.clone()))
            .or_default()
            .push(r.seed);
    }
    by_reason
        .into_iter()
        .map(|(why, cells)| {
            let cells = cells
                .into_iter()
                .map(|((suite, split, steps, d, m), mut seeds)| {
                    // One entry a record: a seed twice is two configurations of its cell.
                    seeds.sort();
                    (suite, split, steps, d, m, seeds)
                })
                .collect();
            (why, cells)
        })
        .collect()
}

/// The stale records in words, for the report (kept, listed, in no cell).
fn stale_text(records: &[RunRecord]) -> String {
    let groups = stale_cells(records);
    let total: usize = groups.iter().flat_map(|(_, c)| c.iter().map(|x| x.5.len())).sum();
    if total == 0 {
        return String::new();
    }
    let mut out = format!(
        "**Stale records** ({total}, kept and in no cell; `preflab bench stale` lists them by cell and `--rerun` \
         makes their cells again under today's code):\n\n"
    );
    for (why, cells) in &groups {
        let n: usize = cells.iter().map(|c| c.5.len()).sum();
        let mut suites: Vec<&str> = cells.iter().map(|c| c.0.as_str()).collect();
        suites.dedup();
        let (k, noun) = (cells.len(), if cells.len() == 1 { "cell" } else { "cells" });
        let _ = writeln!(out, "- {n} {why} ({k} {noun} of {})", suites.join(", "));
    }
    out.push('\n');
    out
}

/// Arguments of `preflab bench stale`.
#[derive(Debug, clap::Args)]
pub struct StaleArgs {
    /// The results folder.
    #[arg(long, default_value = "results")]
    results: PathBuf,
    /// Make the stale cells of the builtin suite again with `bench paper` under today's code
    /// and protocol (the records stay; new ones are written beside them).
    #[arg(long)]
    rerun: bool,
    /// `bench paper`'s working folder for the reruns.
    #[arg(long, default_value = "bench-paper-builtin")]
    out: PathBuf,
}

/// `preflab bench stale`: the cells whose records are stale, why, and (`--rerun`) their runs
/// made again. A rerun is one `bench paper` per (split, steps, dataset) with the stale cells'
/// methods and as many seeds as the protocol asks for.
pub fn stale(a: StaleArgs) -> anyhow::Result<()> {
    let records = load_all(&a.results)?;
    let groups = stale_cells(&records);
    let mut reruns: BTreeMap<(String, usize, String), Vec<String>> = BTreeMap::new();
    for (why, cells) in &groups {
        println!("{why}:");
        for (suite, split, steps, d, m, seeds) in cells {
            let seeds: Vec<String> = seeds.iter().map(u64::to_string).collect();
            println!("  {suite} {split} {steps} steps  {d}  {m}  seeds {}", seeds.join(","));
            if suite == "builtin" {
                reruns.entry((split.clone(), *steps, d.clone())).or_default().push(m.clone());
            }
        }
    }
    if groups.is_empty() {
        println!("no stale records in {}", a.results.display());
    }
    if !a.rerun {
        return Ok(());
    }
    let exe = std::env::current_exe().context("locating the preflab binary")?;
    for ((split, steps, d), mut methods) in reruns {
        methods.sort();
        methods.dedup();
        let args = [
            "bench".to_string(),
            "paper".into(),
            "--split".into(),
            split,
            "--datasets".into(),
            d,
            "--methods".into(),
            methods.join(","),
            "--steps".into(),
            steps.to_string(),
            "--protocol".into(),
            "steps".into(),
            "--results".into(),
            a.results.display().to_string(),
            "--out".into(),
            a.out.display().to_string(),
        ];
        eprintln!("preflab {}", args.join(" "));
        let status = std::process::Command::new(&exe).args(&args).status()?;
        if !status.success() {
            bail!("preflab {} failed ({status})", args.join(" "));
        }
    }
    Ok(())
}

const BEGIN: &str = "<!-- results:begin -->";
const END: &str = "<!-- results:end -->";

/// `preflab bench report`
pub fn report(a: ReportArgs) -> anyhow::Result<()> {
    let records = load_all(&a.results)?;
    // Only current records make cells; the stale ones are listed under the tables.
    let current: Vec<RunRecord> =
        records.iter().filter(|r| a.include_stale || staleness(r).is_none()).cloned().collect();
    let cells = cells(&current);
    let mut text = markdown(&cells);
    text.push_str(&stale_text(&records));
    if let Some(dir) = &a.plots {
        let files = plots(&cells, dir)?;
        if !files.is_empty() {
            text.push_str("Learning curves:\n\n");
            for f in files {
                let _ = writeln!(
                    text,
                    "![{}]({})",
                    f.file_stem().unwrap_or_default().to_string_lossy(),
                    f.display()
                );
            }
            text.push('\n');
        }
    }
    if let Some(readme) = &a.readme {
        let old = std::fs::read_to_string(readme).with_context(|| readme.display().to_string())?;
        // The markers count only on lines of their own (a README may name them in its text).
        let line_at = |marker: &str| {
            let mut at = 0;
            old.split_inclusive('\n').find_map(|line| {
                let here = at;
                at += line.len();
                (line.trim() == marker).then_some(here)
            })
        };
        let (Some(i), Some(j)) = (line_at(BEGIN), line_at(END)) else {
            bail!("{}: no {BEGIN} ... {END} block to replace", readme.display());
        };
        if j < i {
            bail!("{}: {END} comes before {BEGIN}", readme.display());
        }
        let new = format!("{}{BEGIN}\n{text}{}", &old[..i], &old[j..]);
        std::fs::write(readme, new).with_context(|| readme.display().to_string())?;
    }
    if a.json {
        let mut tables: Vec<(&str, &str, &str, usize)> = cells
            .iter()
            .map(|c| (c.suite.as_str(), c.split.as_str(), c.protocol.as_str(), c.steps))
            .collect();
        tables.sort();
        tables.dedup();
        let aggregates: Vec<serde_json::Value> = tables
            .into_iter()
            .filter_map(|(suite, split, protocol, steps)| {
                let here: Vec<&Cell> = cells
                    .iter()
                    .filter(|c| {
                        c.suite == suite && c.split == split && c.protocol == protocol && c.steps == steps
                    })
                    .collect();
                let agg = aggregate(&here)?;
                let find = |d: &str, m: &str| {
                    here.iter().find(|c| c.dataset == d && c.method == m).map(|c| (*c).clone())
                };
                let datasets: Vec<&str> = agg.datasets.iter().map(String::as_str).collect();
                let versus = comparisons(&find, &datasets, "DTR", &AGGREGATE_CORE[1..]);
                Some(serde_json::json!({"suite": suite, "split": split, "protocol": protocol, "steps": steps,
                    "aggregate": agg, "comparisons": versus}))
            })
            .collect();
        let stale: Vec<serde_json::Value> = stale_cells(&records)
            .into_iter()
            .map(|(why, cells)| serde_json::json!({"why": why, "cells": cells}))
            .collect();
        return print_json(
            &serde_json::json!({ "records": records.len(), "cells": cells, "aggregates": aggregates, "stale": stale }),
        );
    }
    print!("{text}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cli::bench::results::tests::record;
    use crate::cli::bench::results::{read_record, record_path, write_record};

    #[test]
    fn a_cell_is_the_newest_configuration_with_its_seeds_mean_and_standard_error() {
        let rs = vec![
            record("maze", "DTR", 0, 10.0, "old", 1),
            record("maze", "DTR", 1, 20.0, "old", 2),
            record("maze", "DTR", 0, 30.0, "new", 3),
            record("maze", "DTR", 1, 50.0, "new", 4),
            record("maze", "Pb-DT", 0, 10.0, "x", 1),
            record("maze", "Pb-DT", 1, 12.0, "x", 1),
        ];
        let cs = cells(&rs);
        let dtr = cs.iter().find(|c| c.method == "DTR").unwrap();
        // Each record's own hash names its seed too; a cell is a configuration over seeds.
        assert_eq!(config_key(&rs[2]), config_key(&rs[3]));
        assert_ne!(config_key(&rs[0]), config_key(&rs[2]));
        assert_eq!(
            (&dtr.config_hash, dtr.seeds.clone(), dtr.superseded),
            (&config_key(&rs[2]), vec![0, 1], 2)
        );
        assert_eq!(dtr.mean, 40.0);
        assert_eq!(dtr.se, Some(10.0)); // sd of (30, 50) is 14.14; / √2 = 10
        assert_eq!(dtr.curve, vec![(50, 20.0), (100, 40.0)]);
        let find = |d: &str, m: &str| cs.iter().find(|c| c.dataset == d && c.method == m).cloned();
        let family = comparisons(&find, &["maze"], "DTR", &["Pb-DT"]);
        let c = &family[0];
        assert_eq!(c.diff, 29.0);
        assert!((c.se.unwrap() - (100.0f64 + 1.0).sqrt()).abs() < 1e-12);
        // Two seeds a side: t = 29/√101 = 2.89 on ≈1 degree of freedom, p ≈ 0.21. Two standard
        // errors would have called it "above".
        let w = c.welch.unwrap();
        assert!((w.t - 29.0 / 101f64.sqrt()).abs() < 1e-12 && w.p > 0.15 && w.p < 0.3, "{w:?}");
        assert_eq!(c.verdict, "not separated");
        let md = markdown(&cs);
        assert!(md.contains("| maze | 11.0 ± 1.0 [10.0, 12.0] (2) | 40.0 ± 10.0 [30.0, 50.0] (2) |"), "{md}");
        assert!(
            md.contains(&format!("maze: DTR − Pb-DT = +29.0 ± 10.0 (Welch p = {:.3}; not separated)", w.p)),
            "{md}"
        );
        assert!(md.contains("2 records of older configurations"), "{md}");
        assert!(!md.contains("What each part of DTR is worth"), "no ablation, no section: {md}");
    }

    #[test]
    fn ablations_are_compared_with_dtr_and_preflab_with_the_authors_code() {
        let rs = vec![
            record("maze", "DTR", 0, 30.0, "a", 1),
            record("maze", "DTR", 1, 34.0, "a", 1),
            record("maze", "DTR eta=0", 0, 10.0, "b", 1),
            record("maze", "DTR eta=0", 1, 14.0, "b", 1),
            record("maze", "DTR oracle r", 0, 40.0, "c", 1),
        ];
        let md = markdown(&cells(&rs));
        assert!(md.contains("What each part of DTR is worth"), "{md}");
        // (32 ± 2) − (12 ± 2): 20 ± 2.8, t = 7.07 on 2 degrees of freedom: p = 0.019, one
        // comparison with a test in this family, so Holm keeps it.
        assert!(md.contains("maze: DTR − DTR eta=0 = +20.0 ± 2.8 (Welch p = 0.019; above)"), "{md}");
        assert!(md.contains("maze: DTR − DTR oracle r = -8.0 (one seed)"), "{md}");
        assert!(!md.contains("against each baseline"), "no baseline, no section: {md}");
        let mut peer = vec![
            record("maze", "DTR authors", 0, 11.0, "d", 1),
            record("maze", "DTR preflab", 0, 12.0, "e", 1),
        ];
        for r in &mut peer {
            r.suite = "peer".into();
        }
        let md = markdown(&cells(&peer));
        assert!(md.contains("maze: DTR preflab − DTR authors = +1.0 (one seed)"), "{md}");
        // The peer script's records name their seed at the top of their inputs: the seeds of
        // one side are one cell, not a newer configuration hiding the older seeds.
        let side = |method: &str, seed: u64, score: f64| {
            let mut r = record("maze", method, seed, score, "p", 1 + seed);
            r.suite = "peer".into();
            r.inputs = serde_json::json!({"suite": "peer", "method": method, "seed": seed,
                "settings": {"steps": 100}, "script": "scripts/authors_peer.py"});
            r
        };
        let peer = vec![
            side("DTR authors", 0, 12.0),
            side("DTR authors", 1, 8.0),
            side("DTR preflab", 0, 12.0),
            side("DTR preflab", 1, 14.0),
        ];
        assert_eq!(config_key(&peer[0]), config_key(&peer[1]));
        let md = markdown(&cells(&peer));
        assert!(md.contains("| maze | 10.0 ± 2.0 [8.0, 12.0] (2) | 13.0 ± 1.0 [12.0, 14.0] (2) |"), "{md}");
        assert!(!md.contains("older configurations"), "{md}");
    }

    #[test]
    fn records_round_trip_and_the_report_rewrites_only_its_block() {
        let dir = std::env::temp_dir().join(format!("preflab-results-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let r = record("maze stitch", "DTR w/o EN", 2, 5.0, &"ab".repeat(32), 1);
        let path = record_path(&dir.join("results"), "builtin", &r.dataset, &r.method, 2, &r.config_hash);
        assert!(path.ends_with("builtin/maze-stitch/dtr-w-o-en-seed2-abababababab.json"));
        write_record(&path, &r).unwrap();
        assert_eq!(read_record(&path).unwrap(), Some(r.clone()));
        assert_eq!(load_all(&dir.join("results")).unwrap(), vec![r.clone()]);
        // A time a run did not report is written as null and read back as NaN.
        let mut untimed = r.clone();
        (untimed.final_eval.seconds, untimed.eval_seconds) = (f64::NAN, f64::NAN);
        let other = dir.join("untimed.json");
        write_record(&other, &untimed).unwrap();
        let back = read_record(&other).unwrap().unwrap();
        assert!(
            back.final_eval.seconds.is_nan() && back.eval_seconds.is_nan() && back.final_eval.score == 5.0
        );
        std::fs::write(dir.join("results/builtin/junk.json"), "{}").unwrap();
        let e = load_all(&dir.join("results")).unwrap_err();
        assert!(format!("{e:#}").contains("junk.json: not a run record"), "{e:#}");
        std::fs::remove_file(dir.join("results/builtin/junk.json")).unwrap();
        let readme = dir.join("README.md");
        std::fs::write(&readme, format!("intro `{BEGIN}`\n{BEGIN}\nthe old block\n{END}\noutro\n")).unwrap();
        report(ReportArgs {
            results: dir.join("results"),
            plots: Some(dir.join("plots")),
            readme: Some(readme.clone()),
            json: true,
            include_stale: true,
        })
        .unwrap();
        let text = std::fs::read_to_string(&readme).unwrap();
        assert!(
            text.starts_with(&format!("intro `{BEGIN}`\n{BEGIN}\n"))
                && text.ends_with(&format!("{END}\noutro\n")),
            "{text}"
        );
        assert!(text.contains("| maze stitch | 5.0 (1) |") && !text.contains("the old block"), "{text}");
        let svg = std::fs::read_to_string(dir.join("plots/builtin-steps-100-maze-stitch.svg")).unwrap();
        assert!(svg.contains("<polyline") && svg.contains("DTR w/o EN (1)"), "{svg}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A record of the protocol's shape: a command naming its learner and environment, a
    /// generated dataset, today's revisions, a committed tree.
    fn current(method: &str, seed: u64, score: f64) -> RunRecord {
        let mut r = record("pendulum-replay", method, seed, score, "h", 1);
        r.inputs = serde_json::json!({"table_steps": 100, "split": "test",
            "command": ["train", "--algo", "dtr", "--env", "pendulum", "--seed", seed.to_string()],
            "preparation": {"env": "pendulum", "policy": "medium-replay"}, "config": {"seed": seed}});
        r.inputs["revisions"] = crate::cli::bench::results::revisions(&r.inputs).unwrap();
        r.commit = "0123abc".into();
        r
    }

    /// Issue 36: a record counts toward a cell only while the code that made it is today's and
    /// was committed; the others are kept, listed with why, and never mixed into a cell.
    #[test]
    fn a_record_counts_only_while_its_revisions_are_todays_and_its_tree_was_committed() {
        let ok = current("DTR", 0, 40.0);
        assert_eq!(staleness(&ok), None);
        let mut learner = current("DTR", 1, 90.0);
        learner.inputs["revisions"]["learner"] = "dtr@0".into();
        let mut dirty = current("DTR", 2, 90.0);
        dirty.commit = "0123abc-dirty".into();
        let mut env = current("DTR", 3, 90.0);
        env.inputs["revisions"]["env"] = "pendulum@0".into();
        let old = record("pendulum-replay", "DTR", 4, 90.0, "h", 1);
        assert!(
            staleness(&learner).unwrap().contains("learner \"dtr@0\" → \"dtr@1\""),
            "{:?}",
            staleness(&learner)
        );
        assert!(staleness(&dirty).unwrap().contains("uncommitted tree"));
        assert!(staleness(&env).unwrap().contains("env \"pendulum@0\" → \"pendulum@1\""));
        assert!(staleness(&old).unwrap().contains("before records carried revisions"));
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("results");
        for r in [&ok, &learner, &dirty, &env, &old] {
            write_record(
                &record_path(&root, "builtin", &r.dataset, &r.method, r.seed, &format!("{:0>12}", r.seed)),
                r,
            )
            .unwrap();
        }
        let readme = dir.path().join("README.md");
        std::fs::write(&readme, format!("{BEGIN}\n{END}\n")).unwrap();
        let args = |readme: Option<PathBuf>| ReportArgs {
            results: root.clone(),
            plots: None,
            readme,
            json: false,
            include_stale: false,
        };
        report(args(Some(readme.clone()))).unwrap();
        let text = std::fs::read_to_string(&readme).unwrap();
        // Only seed 0's 40.0 is the cell; the four stale records (each 90.0) are listed.
        assert!(text.contains("| pendulum-replay | 40.0 (1) |"), "{text}");
        assert!(text.contains("**Stale records** (4,"), "{text}");
        for why in ["uncommitted tree", "before records carried revisions", "learner", "env"] {
            assert!(text.contains(why), "{why}: {text}");
        }
        let groups = stale_cells(&load_all(&root).unwrap());
        let seeds: Vec<u64> = groups.iter().flat_map(|(_, c)| c.iter().flat_map(|x| x.5.clone())).collect();
        assert_eq!(seeds.len(), 4, "{groups:?}");
    }
}
