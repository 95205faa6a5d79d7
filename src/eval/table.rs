//! Tables like the paper's: per method × plane, SR as k/n and SPL as mean ± SD, with the
//! episode-level row, as Markdown and JSON.

use serde::Serialize;

use super::score::EpisodeScore;
use crate::ingest::case::PLANE_IDS;

/// One scored episode of one method.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EpisodeRecord {
    /// Method (or ablation) label.
    pub method: String,
    /// Run number within the method.
    pub run: u32,
    /// The scores.
    pub score: EpisodeScore,
}

/// SR and SPL of one method on one plane (or on whole episodes).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlaneCell {
    /// Plane id, or `"episode"` for the episode criterion.
    pub plane: String,
    /// `k`: successful episodes.
    pub successes: usize,
    /// `n`: episodes.
    pub episodes: usize,
    /// Mean SPL over the episodes.
    pub spl_mean: f64,
    /// Sample standard deviation (n − 1) of SPL; 0 for one episode.
    pub spl_sd: f64,
}

/// One method's row.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MethodRow {
    /// Method label.
    pub method: String,
    /// One cell per plane, in `PLANE_IDS` order.
    pub planes: Vec<PlaneCell>,
    /// The episode criterion (all six planes, mean deviation ≤ δ).
    pub episode: PlaneCell,
}

/// The table, methods in order of first appearance.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Table {
    /// One row per method.
    pub rows: Vec<MethodRow>,
}

/// Mean and sample standard deviation (n − 1; 0 for n ≤ 1; NaN mean for n = 0).
pub fn mean_sd(xs: &[f64]) -> (f64, f64) {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (mean, 0.0);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, var.sqrt())
}

fn cell(plane: &str, outcomes: &[(bool, f64)]) -> PlaneCell {
    let spl: Vec<f64> = outcomes.iter().map(|o| o.1).collect();
    let (spl_mean, spl_sd) = mean_sd(&spl);
    PlaneCell {
        plane: plane.to_string(),
        successes: outcomes.iter().filter(|o| o.0).count(),
        episodes: outcomes.len(),
        spl_mean,
        spl_sd,
    }
}

impl Table {
    /// Aggregates `records` per method. A plane missing from an episode's scores counts as
    /// a failure with SPL 0.
    pub fn from_episodes(records: &[EpisodeRecord]) -> Table {
        let mut methods: Vec<&str> = Vec::new();
        for r in records {
            if !methods.contains(&r.method.as_str()) {
                methods.push(&r.method);
            }
        }
        let rows = methods
            .into_iter()
            .map(|m| {
                let eps: Vec<&EpisodeScore> = records
                    .iter()
                    .filter(|r| r.method == m)
                    .map(|r| &r.score)
                    .collect();
                let planes = PLANE_IDS
                    .iter()
                    .map(|id| {
                        let o: Vec<(bool, f64)> = eps
                            .iter()
                            .map(|e| {
                                e.planes
                                    .iter()
                                    .find(|p| p.plane == *id)
                                    .map_or((false, 0.0), |p| (p.success, p.spl))
                            })
                            .collect();
                        cell(id, &o)
                    })
                    .collect();
                let o: Vec<(bool, f64)> = eps.iter().map(|e| (e.success, e.spl)).collect();
                MethodRow {
                    method: m.to_string(),
                    planes,
                    episode: cell("episode", &o),
                }
            })
            .collect();
        Table { rows }
    }

    /// Two Markdown tables (SR as k/n, SPL as mean ± SD), columns in `PLANE_IDS` order and
    /// then the episode criterion.
    pub fn to_markdown(&self) -> String {
        let mut out = String::new();
        let header = format!(
            "| method | {} | episode |\n|---|{}---|\n",
            PLANE_IDS.join(" | "),
            "---|".repeat(6)
        );
        let mut section = |title: &str, cell: &dyn Fn(&PlaneCell) -> String| {
            out.push_str(title);
            out.push_str(&header);
            for r in &self.rows {
                let cells: Vec<String> = r.planes.iter().chain([&r.episode]).map(cell).collect();
                out.push_str(&format!("| {} | {} |\n", r.method, cells.join(" | ")));
            }
        };
        section("Success rate (SR, k/n)\n\n", &|c| {
            format!("{}/{}", c.successes, c.episodes)
        });
        section(
            "\nSuccess weighted by path length (SPL, mean ± SD)\n\n",
            &|c| format!("{:.3} ± {:.3}", c.spl_mean, c.spl_sd),
        );
        out
    }

    /// The table as pretty JSON (the field names of [`MethodRow`] and [`PlaneCell`]).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a table of numbers and strings serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_sample_sd() {
        let (m, sd) = mean_sd(&[1.0, 0.5, 0.0]);
        assert_eq!(m, 0.5);
        assert_eq!(sd, 0.5);
        assert_eq!(mean_sd(&[0.7]), (0.7, 0.0));
    }
}
