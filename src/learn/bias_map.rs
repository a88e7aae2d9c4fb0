//! The reward-bias map: where on the state plane (envs::plane) the learned reward is wrong.
//! Every dataset row is placed in a cell of a `grid` × `grid` raster and each cell shows, for
//! each normalization of relabel.rs:
//! - `mean`: the combined reward r̂(s, a) = (1/M) Σ_m s_m(s, a), averaged over the cell's rows;
//! - `std`: the disagreement, std over members of s_m(s, a), averaged over the cell's rows;
//! - `bias`: learned minus true, averaged over the cell's rows, where the truth is known.
//!
//! s_m is member m's reward as that normalization scales it: `none`, the raw r̂_m; `ensemble`
//! (Eq. 10), r̂_m z-scored with its own μ_m, σ_m; `mean-then-normalize`, r̂_m shifted and
//! scaled by the μ, σ of the member mean (so the combined reward is the z-scored mean). The
//! truth is compared in the same units: raw for `none`, z-scored for the other two. That is the
//! paper's Fig. 5a point drawn on the states: z-scoring the mean stretches its errors where the
//! members disagree, z-scoring each member first does not.

use super::relabel::Normalization;
use crate::data::Dataset;
use crate::envs::plane::Plane;
use crate::learn::{Error, Result};
use serde::Serialize;

/// The normalizations the map compares.
pub const NORMALIZATIONS: [Normalization; 3] =
    [Normalization::None, Normalization::Ensemble, Normalization::MeanThenNormalize];

/// Cells per side by default (small enough to redraw at 60 fps as a 48 × 48 image).
pub const DEFAULT_GRID: usize = 48;
/// The most cells per side a request may ask for.
pub const MAX_GRID: usize = 256;

/// One normalization's layers; `None` where a cell has no rows.
#[derive(Debug, Clone, Serialize)]
pub struct Layers {
    /// The normalization.
    pub normalization: Normalization,
    /// Combined reward per cell.
    pub mean: Vec<Option<f32>>,
    /// Member disagreement per cell.
    pub std: Vec<Option<f32>>,
    /// Learned minus true per cell (absent when the truth is unknown).
    pub bias: Option<Vec<Option<f32>>>,
}

/// The map of one reward model over one dataset.
#[derive(Debug, Clone, Serialize)]
pub struct BiasMap {
    /// The plane (axes, bounds, background).
    pub plane: Plane,
    /// Cells per side; cell `j * grid + i` is column i (x), row j (y, up).
    pub grid: usize,
    /// Dataset rows per cell.
    pub count: Vec<u32>,
    /// True reward per cell, where known.
    pub truth: Option<Vec<Option<f32>>>,
    /// One entry per normalization of [`NORMALIZATIONS`].
    pub layers: Vec<Layers>,
}

fn mean_std(x: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let n = x.clone().count() as f64;
    let mean = x.clone().sum::<f64>() / n;
    let var = x.map(|v| (v - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// Member m's scaling under `norm`: s_m = (r̂_m − shift_m) / scale_m.
fn scaling(members: &[Vec<f32>], norm: Normalization) -> Vec<(f64, f64)> {
    let m = members.len();
    match norm {
        Normalization::Ensemble => members
            .iter()
            .map(|r| {
                let (mu, sd) = mean_std(r.iter().map(|v| f64::from(*v)));
                (mu, if sd > 0.0 { sd } else { 1.0 })
            })
            .collect(),
        Normalization::MeanThenNormalize => {
            let n = members.first().map_or(0, Vec::len);
            let mean = (0..n).map(|i| members.iter().map(|r| f64::from(r[i])).sum::<f64>() / m as f64);
            let (mu, sd) = mean_std(mean);
            vec![(mu, if sd > 0.0 { sd } else { 1.0 }); m]
        }
        Normalization::None | Normalization::MinMax => vec![(0.0, 1.0); m],
    }
}

/// Accumulates per-cell sums, then averages.
struct Raster {
    sum: Vec<f64>,
}

impl Raster {
    fn new(cells: usize) -> Raster {
        Raster { sum: vec![0.0; cells] }
    }
    fn finish(self, count: &[u32]) -> Vec<Option<f32>> {
        self.sum.iter().zip(count).map(|(s, &c)| (c > 0).then(|| (s / f64::from(c)) as f32)).collect()
    }
}

/// The map of `members` (`[M][rows]`, raw member rewards of `ds`'s rows) on `plane`; `truth`
/// is the true reward per row when known.
pub fn bias_map(
    ds: &Dataset,
    members: &[Vec<f32>],
    truth: Option<&[f32]>,
    plane: Plane,
    grid: usize,
) -> Result<BiasMap> {
    let grid = grid.clamp(2, MAX_GRID);
    let rows = ds.len();
    if members.is_empty() || members.iter().any(|r| r.len() != rows) {
        return Err(Error::Invalid(format!("the reward members do not cover the dataset's {rows} rows")));
    }
    if truth.is_some_and(|t| t.len() != rows) {
        return Err(Error::invalid("the true rewards do not cover the dataset"));
    }
    let cells = grid * grid;
    let cell_of: Vec<Option<usize>> =
        (0..rows).map(|i| plane.point(ds.observations.row(i)).and_then(|p| plane.cell(p, grid))).collect();
    let mut count = vec![0u32; cells];
    for c in cell_of.iter().flatten() {
        count[*c] += 1;
    }
    let truth_map = truth.map(|t| {
        let mut r = Raster::new(cells);
        for (i, c) in cell_of.iter().enumerate() {
            if let Some(c) = c {
                r.sum[*c] += f64::from(t[i]);
            }
        }
        r.finish(&count)
    });
    let truth_z = truth.map(|t| {
        let (mu, sd) = mean_std(t.iter().map(|v| f64::from(*v)));
        let sd = if sd > 0.0 { sd } else { 1.0 };
        t.iter().map(|v| (f64::from(*v) - mu) / sd).collect::<Vec<f64>>()
    });
    let m = members.len() as f64;
    let mut layers = Vec::new();
    for norm in NORMALIZATIONS {
        let scale = scaling(members, norm);
        let (mut mean, mut std, mut bias) = (Raster::new(cells), Raster::new(cells), Raster::new(cells));
        for (i, c) in cell_of.iter().enumerate() {
            let Some(c) = *c else { continue };
            let s = members.iter().zip(&scale).map(|(r, (shift, sd))| (f64::from(r[i]) - shift) / sd);
            let (mu, sd) = mean_std(s);
            debug_assert!(m > 0.0);
            mean.sum[c] += mu;
            std.sum[c] += sd;
            if let (Some(t), Some(tz)) = (truth, &truth_z) {
                let true_here = if norm == Normalization::None { f64::from(t[i]) } else { tz[i] };
                bias.sum[c] += mu - true_here;
            }
        }
        layers.push(Layers {
            normalization: norm,
            mean: mean.finish(&count),
            std: std.finish(&count),
            bias: truth.map(|_| bias.finish(&count)),
        });
    }
    Ok(BiasMap { plane, grid, count, truth: truth_map, layers })
}

impl BiasMap {
    /// The `n` cells with rows where the members disagree most (under ensemble normalization,
    /// which puts every member on one scale), most uncertain first.
    pub fn most_uncertain(&self, n: usize) -> Vec<usize> {
        let layer = self
            .layers
            .iter()
            .find(|l| l.normalization == Normalization::Ensemble)
            .expect("the map has the ensemble layer");
        let mut cells: Vec<(usize, f32)> =
            layer.std.iter().enumerate().filter_map(|(c, s)| s.map(|s| (c, s))).collect();
        cells.sort_by(|a, b| b.1.total_cmp(&a.1));
        cells.into_iter().take(n).map(|(c, _)| c).collect()
    }

    /// The dataset rows that fall in `cells`.
    pub fn rows_in(&self, ds: &Dataset, cells: &[usize]) -> Vec<usize> {
        let want: std::collections::HashSet<usize> = cells.iter().copied().collect();
        (0..ds.len())
            .filter(|&i| {
                self.plane
                    .point(ds.observations.row(i))
                    .and_then(|p| self.plane.cell(p, self.grid))
                    .is_some_and(|c| want.contains(&c))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::Matrix;

    /// Four mountain-car rows, two per cell of a 2 × 2 grid (left and right of the valley).
    fn dataset() -> Dataset {
        let obs = vec![-1.0, -0.05, -1.0, -0.05, 0.5, 0.05, 0.5, 0.05];
        Dataset::from_rows(Matrix::new(2, obs), Matrix::new(1, vec![0.0; 4]))
    }

    #[test]
    fn cells_average_their_rows_and_show_where_members_disagree_and_where_the_reward_is_off() {
        let ds = dataset();
        // Members agree on the left cell, disagree on the right.
        let members = vec![vec![1.0, 1.0, 0.0, 2.0], vec![1.0, 1.0, 4.0, 2.0]];
        let truth = [1.0, 1.0, 1.0, 1.0];
        let map = bias_map(&ds, &members, Some(&truth), Plane::of("mountain-car").unwrap(), 2).unwrap();
        assert_eq!(map.count, vec![2, 0, 0, 2]);
        let none = &map.layers[0];
        assert_eq!(none.mean, vec![Some(1.0), None, None, Some(2.0)]);
        // Right cell: rows (0, 4) → std 2, (2, 2) → std 0: mean 1.
        assert_eq!(none.std, vec![Some(0.0), None, None, Some(1.0)]);
        assert_eq!(none.bias.as_ref().unwrap(), &vec![Some(0.0), None, None, Some(1.0)]);
        assert_eq!(map.truth.as_ref().unwrap()[0], Some(1.0));
        assert_eq!(map.most_uncertain(1), vec![3]);
        assert_eq!(map.rows_in(&ds, &[3]), vec![2, 3]);
        // Ensemble normalization: each member z-scored, so the combined mean over the data is 0.
        let ens = &map.layers[1];
        let total: f32 = ens.mean.iter().flatten().sum();
        assert!(total.abs() < 1e-5, "{total}");
        assert!(map.layers[2].mean[0].unwrap() < 0.0, "mean-then-normalize: the low cell is below 0");
    }

    #[test]
    fn a_model_that_does_not_cover_the_dataset_is_refused() {
        let ds = dataset();
        let err = bias_map(&ds, &[vec![0.0; 3]], None, Plane::of("mountain-car").unwrap(), 8).unwrap_err();
        assert!(err.to_string().contains("4 rows"), "{err}");
    }
}
