//! Minimum-cost assignment (the Hungarian step of the set decoder's loss), exact, with scipy's
//! `linear_sum_assignment` semantics: rectangular costs, `min(rows, cols)` pairs, rows sorted.
//!
//! The solver is the shortest-augmenting-path Hungarian method with potentials, O(n² m) for
//! n <= m (a tall matrix is solved transposed). For the set decoder, [`match_slots`] reduces
//! "m slots to |S_t| targets or the null target" to that rectangular problem.

use crate::core::error::{Error, Result};

/// The minimum-cost assignment of a `rows x cols` row-major cost matrix: `(row, col)` pairs,
/// one per row if `rows <= cols`, else one per column, sorted by row.
///
/// ```
/// # use wksp_operators::models::matching::linear_sum_assignment;
/// let cost = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
/// assert_eq!(linear_sum_assignment(&cost, 3, 3).unwrap(), vec![(0, 1), (1, 0), (2, 2)]);
/// ```
pub fn linear_sum_assignment(cost: &[f64], rows: usize, cols: usize) -> Result<Vec<(usize, usize)>> {
    if cost.len() != rows * cols {
        return Err(Error::Internal(format!("cost matrix has {} entries, not {rows} x {cols}", cost.len())));
    }
    if let Some(i) = cost.iter().position(|c| !c.is_finite()) {
        return Err(Error::Data {
            location: Default::default(),
            message: format!("assignment cost [{}, {}] is {}", i / cols.max(1), i % cols.max(1), cost[i]),
        });
    }
    if rows == 0 || cols == 0 {
        return Ok(Vec::new());
    }
    if rows <= cols {
        Ok(solve(|r, c| cost[r * cols + c], rows, cols).into_iter().enumerate().collect())
    } else {
        let mut pairs: Vec<(usize, usize)> = solve(|r, c| cost[c * cols + r], cols, rows).into_iter().enumerate().map(|(c, r)| (r, c)).collect();
        pairs.sort_unstable();
        Ok(pairs)
    }
}

/// For `n <= m`: the column of each row in a minimum-cost assignment.
fn solve(a: impl Fn(usize, usize) -> f64, n: usize, m: usize) -> Vec<usize> {
    // 1-based potentials and matching, column 0 a virtual start (the classic formulation).
    let mut u = vec![0.0f64; n + 1];
    let mut v = vec![0.0f64; m + 1];
    let mut row_of = vec![0usize; m + 1];
    let mut way = vec![0usize; m + 1];
    for i in 1..=n {
        row_of[0] = i;
        let mut j0 = 0;
        let mut minv = vec![f64::INFINITY; m + 1];
        let mut used = vec![false; m + 1];
        loop {
            used[j0] = true;
            let i0 = row_of[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0;
            for j in 1..=m {
                if !used[j] {
                    let cur = a(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=m {
                if used[j] {
                    u[row_of[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if row_of[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            row_of[j0] = row_of[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut col_of = vec![0; n];
    for j in 1..=m {
        if row_of[j] > 0 {
            col_of[row_of[j] - 1] = j - 1;
        }
    }
    col_of
}

/// The set decoder's matching σ: for each of `slots` slots, the target it reconstructs
/// (`Some(i)`, i < `targets`) or the null target (`None`), minimizing
/// `Σ_j cost(σ(j), j)` with every target used exactly once (`targets <= slots`).
///
/// `cost(Some(i), j)` is the cost of slot j reconstructing target i and `cost(None, j)` the
/// cost of slot j being empty. Unmatched slots pay `cost(None, j)`, so the problem is the
/// rectangular assignment of targets to slots under `cost(Some(i), j) - cost(None, j)`.
pub fn match_slots(slots: usize, targets: usize, cost: impl Fn(Option<usize>, usize) -> f64) -> Result<Vec<Option<usize>>> {
    if targets > slots {
        return Err(Error::Config(format!("a salient set of {targets} elements does not fit in {slots} decoder slots")));
    }
    let mut reduced = Vec::with_capacity(targets * slots);
    for i in 0..targets {
        for j in 0..slots {
            reduced.push(cost(Some(i), j) - cost(None, j));
        }
    }
    let mut sigma = vec![None; slots];
    for (i, j) in linear_sum_assignment(&reduced, targets, slots)? {
        sigma[j] = Some(i);
    }
    Ok(sigma)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The optimal total by enumerating every injective map of the smaller side.
    fn brute_force(cost: &[f64], rows: usize, cols: usize) -> f64 {
        fn go(cost: &[f64], rows: usize, cols: usize, r: usize, used: &mut Vec<bool>, transposed: bool) -> f64 {
            let (n, m) = if transposed { (cols, rows) } else { (rows, cols) };
            if r == n {
                return 0.0;
            }
            let mut best = f64::INFINITY;
            for c in 0..m {
                if !used[c] {
                    used[c] = true;
                    let x = if transposed { cost[c * cols + r] } else { cost[r * cols + c] };
                    best = best.min(x + go(cost, rows, cols, r + 1, used, transposed));
                    used[c] = false;
                }
            }
            best
        }
        let transposed = rows > cols;
        go(cost, rows, cols, 0, &mut vec![false; rows.max(cols)], transposed)
    }

    fn total(cost: &[f64], cols: usize, pairs: &[(usize, usize)]) -> f64 {
        pairs.iter().map(|&(r, c)| cost[r * cols + c]).sum()
    }

    fn check(cost: &[f64], rows: usize, cols: usize) {
        let pairs = linear_sum_assignment(cost, rows, cols).unwrap();
        assert_eq!(pairs.len(), rows.min(cols));
        let mut seen_r: Vec<usize> = pairs.iter().map(|p| p.0).collect();
        let mut seen_c: Vec<usize> = pairs.iter().map(|p| p.1).collect();
        assert!(seen_r.windows(2).all(|w| w[0] < w[1]), "rows sorted and distinct");
        seen_c.sort_unstable();
        seen_c.dedup();
        seen_r.dedup();
        assert_eq!(seen_c.len(), pairs.len(), "columns distinct");
        let expected = brute_force(cost, rows, cols);
        assert!((total(cost, cols, &pairs) - expected).abs() < 1e-9, "{rows}x{cols}: {} vs {expected}", total(cost, cols, &pairs));
    }

    #[test]
    fn optimal_on_random_square_and_rectangular_matrices() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..400 {
            let rows = rng.random_range(1..=7);
            let cols = rng.random_range(1..=7);
            let cost: Vec<f64> = (0..rows * cols).map(|_| rng.random_range(-5.0..5.0)).collect();
            check(&cost, rows, cols);
        }
    }

    #[test]
    fn optimal_with_many_ties() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        for _ in 0..400 {
            let rows = rng.random_range(1..=7);
            let cols = rng.random_range(1..=7);
            let cost: Vec<f64> = (0..rows * cols).map(|_| f64::from(rng.random_range(0..3u8))).collect();
            check(&cost, rows, cols);
        }
        check(&[1.0; 16], 4, 4);
    }

    #[test]
    fn sixteen_slots_against_brute_force_on_the_small_side() {
        // 16 slots x up to 4 targets: brute force enumerates the targets' slots.
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        for targets in 0..=4 {
            let cost: Vec<f64> = (0..targets * 16).map(|_| rng.random_range(0.0..1.0)).collect();
            check(&cost, targets, 16);
            let transposed: Vec<f64> = (0..16 * targets).map(|k| cost[(k % targets.max(1)) * 16 + k / targets.max(1)]).collect();
            if targets > 0 {
                check(&transposed, 16, targets);
            }
        }
    }

    #[test]
    fn slot_matching_uses_every_target_once_and_prefers_cheap_slots() {
        // Slot 2 reconstructs target 0 best, slot 0 target 1; emptiness costs 1 everywhere.
        let c = |i: Option<usize>, j: usize| match (i, j) {
            (None, _) => 1.0,
            (Some(0), 2) | (Some(1), 0) => 0.0,
            _ => 5.0,
        };
        assert_eq!(match_slots(4, 2, c).unwrap(), vec![Some(1), None, Some(0), None]);
        assert!(match_slots(2, 3, c).is_err());
        let nan = |_: Option<usize>, _: usize| f64::NAN;
        assert!(match_slots(2, 1, nan).is_err());
    }
}
