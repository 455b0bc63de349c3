//! Sparse ground truth: per query, the sorted database indices of its hard and soft matches.

use crate::error::{GanlocError, Result};

/// What a (query, database) pair counts as.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Label {
    /// A hard ground-truth match (must be found).
    Positive,
    /// A soft-only match (may match): the metrics ignore the pair.
    Ignored,
    /// Not a match.
    Negative,
}

/// A borrowed CSR pattern: row `q` holds `indices[indptr[q]..indptr[q + 1]]`, strictly
/// increasing database indices in `0..n_db`.
#[derive(Clone, Copy, Debug)]
pub struct Csr<'a> {
    indptr: &'a [i64],
    indices: &'a [i64],
}

impl<'a> Csr<'a> {
    /// Checks and wraps a CSR pattern with `n_q` rows over `0..n_db`.
    ///
    /// # Errors
    /// [`GanlocError::Shape`] (naming `arg`) when `indptr` does not have `n_q + 1` entries,
    /// does not start at 0, decreases, or does not end at `indices.len()`, or when a row's
    /// indices are out of range or not strictly increasing.
    pub fn new(arg: &'static str, n_q: usize, n_db: usize, indptr: &'a [i64], indices: &'a [i64]) -> Result<Self> {
        if indptr.len() != n_q + 1 {
            return Err(GanlocError::shape(
                arg,
                format!("indptr must have n_q + 1 = {} entries, got {}", n_q + 1, indptr.len()),
            ));
        }
        if indptr[0] != 0 {
            return Err(GanlocError::shape(arg, format!("indptr must start at 0, got {}", indptr[0])));
        }
        if indptr[n_q] != indices.len() as i64 {
            return Err(GanlocError::shape(
                arg,
                format!("indptr must end at len(indices) = {}, got {}", indices.len(), indptr[n_q]),
            ));
        }
        for q in 0..n_q {
            let (a, b) = (indptr[q], indptr[q + 1]);
            if b < a {
                return Err(GanlocError::shape(arg, format!("indptr decreases at row {q} ({a} -> {b})")));
            }
            let row = &indices[a as usize..b as usize];
            for (k, &j) in row.iter().enumerate() {
                if j < 0 || j as u64 >= n_db as u64 {
                    return Err(GanlocError::shape(arg, format!("query {q}: database index {j} outside 0..{n_db}")));
                }
                if k > 0 && row[k - 1] >= j {
                    return Err(GanlocError::shape(arg, format!("query {q}: indices must be strictly increasing")));
                }
            }
        }
        Ok(Self { indptr, indices })
    }

    /// The sorted database indices of row `q`.
    #[inline]
    pub fn row(&self, q: usize) -> &'a [i64] {
        &self.indices[self.indptr[q] as usize..self.indptr[q + 1] as usize]
    }

    /// Number of stored pairs.
    pub fn nnz(&self) -> usize {
        self.indices.len()
    }
}

/// Hard and soft ground truth of an `n_q × n_db` place-recognition problem.
///
/// A pair in `hard` is a match; a pair in `soft` but not in `hard` is ignored by every metric;
/// every other pair is a non-match.
#[derive(Clone, Copy, Debug)]
pub struct GroundTruth<'a> {
    /// Number of queries.
    pub n_q: usize,
    /// Number of database entries.
    pub n_db: usize,
    hard: Csr<'a>,
    soft: Csr<'a>,
}

impl<'a> GroundTruth<'a> {
    /// Checks and wraps the two CSR patterns (the soft one may overlap the hard one).
    ///
    /// # Errors
    /// [`GanlocError::Shape`] when `n_q` or `n_db` is 0 or a pattern is malformed
    /// (see [`Csr::new`]).
    pub fn new(
        n_q: usize,
        n_db: usize,
        hard_indptr: &'a [i64],
        hard_indices: &'a [i64],
        soft_indptr: &'a [i64],
        soft_indices: &'a [i64],
    ) -> Result<Self> {
        if n_q == 0 || n_db == 0 {
            return Err(GanlocError::shape(
                "gt",
                format!("needs at least one query and one database entry, got {n_q} x {n_db}"),
            ));
        }
        let hard = Csr::new("gt (hard)", n_q, n_db, hard_indptr, hard_indices)?;
        let soft = Csr::new("gt (soft)", n_q, n_db, soft_indptr, soft_indices)?;
        Ok(Self { n_q, n_db, hard, soft })
    }

    /// The hard matches of query `q` (sorted).
    #[inline]
    pub fn hard_row(&self, q: usize) -> &'a [i64] {
        self.hard.row(q)
    }

    /// The soft matches of query `q` (sorted; may include hard ones).
    #[inline]
    pub fn soft_row(&self, q: usize) -> &'a [i64] {
        self.soft.row(q)
    }

    /// The label of pair `(q, j)` (binary search; `q < n_q`, `j < n_db`).
    pub fn label(&self, q: usize, j: usize) -> Label {
        let j = j as i64;
        if self.hard_row(q).binary_search(&j).is_ok() {
            Label::Positive
        } else if self.soft_row(q).binary_search(&j).is_ok() {
            Label::Ignored
        } else {
            Label::Negative
        }
    }

    /// Number of hard pairs.
    pub fn n_hard_pairs(&self) -> usize {
        self.hard.nnz()
    }

    /// Number of queries with at least one hard match.
    pub fn n_positive_queries(&self) -> usize {
        (0..self.n_q).filter(|&q| !self.hard_row(q).is_empty()).count()
    }
}

/// Walks the labels of one row `0..n_db` in order with two cursors (no search).
pub(crate) struct RowLabeler<'a> {
    hard: &'a [i64],
    soft: &'a [i64],
    hi: usize,
    si: usize,
}

impl<'a> RowLabeler<'a> {
    pub(crate) fn new(hard: &'a [i64], soft: &'a [i64]) -> Self {
        Self { hard, soft, hi: 0, si: 0 }
    }

    /// The label of column `j`; calls must come with strictly increasing `j`.
    #[inline]
    pub(crate) fn next(&mut self, j: i64) -> Label {
        if self.hi < self.hard.len() && self.hard[self.hi] == j {
            self.hi += 1;
            return Label::Positive;
        }
        while self.si < self.soft.len() && self.soft[self.si] < j {
            self.si += 1;
        }
        if self.si < self.soft.len() && self.soft[self.si] == j {
            Label::Ignored
        } else {
            Label::Negative
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validates_csr() {
        assert!(Csr::new("gt", 2, 3, &[0, 1, 2], &[0, 2]).is_ok());
        assert!(Csr::new("gt", 2, 3, &[0, 1], &[0]).is_err()); // too short
        assert!(Csr::new("gt", 2, 3, &[1, 1, 2], &[0, 2]).is_err()); // bad start
        assert!(Csr::new("gt", 2, 3, &[0, 2, 1], &[0, 2]).is_err()); // decreasing / bad end
        assert!(Csr::new("gt", 1, 3, &[0, 2], &[2, 1]).is_err()); // unsorted
        assert!(Csr::new("gt", 1, 3, &[0, 2], &[1, 1]).is_err()); // duplicate
        assert!(Csr::new("gt", 1, 3, &[0, 1], &[3]).is_err()); // out of range
        assert!(Csr::new("gt", 1, 3, &[0, 1], &[-1]).is_err());
        assert!(GroundTruth::new(0, 3, &[0], &[], &[0], &[]).is_err());
    }

    #[test]
    fn labels_and_labeler_agree() {
        // hard: q0 -> {1}, q1 -> {}; soft: q0 -> {0, 1, 2}, q1 -> {3}
        let gt = GroundTruth::new(2, 4, &[0, 1, 1], &[1], &[0, 3, 4], &[0, 1, 2, 3]).expect("valid");
        assert_eq!(gt.n_positive_queries(), 1);
        assert_eq!(gt.n_hard_pairs(), 1);
        for q in 0..2 {
            let mut l = RowLabeler::new(gt.hard_row(q), gt.soft_row(q));
            for j in 0..4 {
                assert_eq!(l.next(j as i64), gt.label(q, j), "q={q} j={j}");
            }
        }
        assert_eq!(gt.label(0, 1), Label::Positive);
        assert_eq!(gt.label(0, 2), Label::Ignored);
        assert_eq!(gt.label(0, 3), Label::Negative);
        assert_eq!(gt.label(1, 3), Label::Ignored);
    }
}
