//! Dense strictly convex QP solver: Goldfarb-Idnani dual active-set method.
//!
//!   min 0.5 x'Hx + g'x   s.t.   lb <= x <= ub,   cl <= C x <= cu
//!
//! Chosen for the condensed NMPC QP (80 variables, box-constrained rotor speeds, rarely active
//! rate limits): it starts from the unconstrained minimum and adds only violated constraints, so
//! it costs one Cholesky plus a few rank-one updates, and it solves the QP exactly (to rounding),
//! which is what matching acados' RTI iterates to 1e-5 m needs. All storage is allocated once.

/// Why a QP could not be solved.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum QpError {
    #[error("the QP Hessian is not positive definite")]
    NotPositiveDefinite,
    #[error("the QP is infeasible")]
    Infeasible,
    #[error("the QP hit its iteration cap ({0})")]
    IterationLimit(usize),
}

impl QpError {
    /// What a user can change when this happens.
    pub fn hint(&self) -> &'static str {
        match self {
            QpError::NotPositiveDefinite => "every weight in q_* and r must be > 0 and finite",
            QpError::Infeasible => {
                "the input bounds leave no feasible step: check quadrotor.rotor_krpm_max and the soft-constraint bound"
            }
            QpError::IterationLimit(_) => "raise qp_max_iterations, or lower the collision weight",
        }
    }
}

/// Outcome of a solve.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct QpInfo {
    /// Active-set changes (additions and removals).
    pub iterations: usize,
    /// Constraints active at the solution.
    pub active: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Constraint {
    BoxLower(usize),
    BoxUpper(usize),
    GeneralLower(usize),
    GeneralUpper(usize),
}

/// Problem data (filled by the caller) and solver workspace.
#[derive(Debug, Clone)]
pub struct DenseQp {
    pub n: usize,
    pub m: usize,
    /// Hessian, row-major n x n (symmetric; only the lower triangle is read).
    pub h: Vec<f64>,
    pub g: Vec<f64>,
    pub lb: Vec<f64>,
    pub ub: Vec<f64>,
    /// General constraint rows, row-major m x n.
    pub c: Vec<f64>,
    pub cl: Vec<f64>,
    pub cu: Vec<f64>,
    /// The solution.
    pub x: Vec<f64>,
    pub max_iterations: usize,
    /// Column-major J with J' H J = I and J' N_active = [R; 0].
    j: Vec<f64>,
    /// Column-major upper-triangular R (n x n, top-left q x q used).
    r: Vec<f64>,
    active: Vec<Constraint>,
    duals: Vec<f64>,
    d: Vec<f64>,
    z: Vec<f64>,
    step: Vec<f64>,
    l: Vec<f64>,
}

const VIOLATION_TOL: f64 = 1e-11;

impl DenseQp {
    /// Workspace for `n` variables and `m` general constraints (bounds start at +-inf).
    pub fn new(n: usize, m: usize) -> Self {
        Self {
            n,
            m,
            h: vec![0.0; n * n],
            g: vec![0.0; n],
            lb: vec![f64::NEG_INFINITY; n],
            ub: vec![f64::INFINITY; n],
            c: vec![0.0; m * n],
            cl: vec![f64::NEG_INFINITY; m],
            cu: vec![f64::INFINITY; m],
            x: vec![0.0; n],
            max_iterations: 10 * (n + m) + 100,
            j: vec![0.0; n * n],
            r: vec![0.0; n * n],
            active: Vec::with_capacity(n),
            duals: Vec::with_capacity(n),
            d: vec![0.0; n],
            z: vec![0.0; n],
            step: vec![0.0; n],
            l: vec![0.0; n * n],
        }
    }

    /// The active constraints as (is a bound, row or variable index, sign of the normal,
    /// Lagrange multiplier); used by tests to check the KKT conditions.
    pub fn active_set(&self) -> impl Iterator<Item = (bool, usize, f64, f64)> + '_ {
        self.active.iter().zip(&self.duals).map(|(c, &u)| match *c {
            Constraint::BoxLower(i) => (true, i, 1.0, u),
            Constraint::BoxUpper(i) => (true, i, -1.0, u),
            Constraint::GeneralLower(i) => (false, i, 1.0, u),
            Constraint::GeneralUpper(i) => (false, i, -1.0, u),
        })
    }

    fn normal_dot(&self, c: Constraint, v: &[f64]) -> f64 {
        let n = self.n;
        match c {
            Constraint::BoxLower(i) => v[i],
            Constraint::BoxUpper(i) => -v[i],
            Constraint::GeneralLower(i) => dot(&self.c[i * n..(i + 1) * n], v),
            Constraint::GeneralUpper(i) => -dot(&self.c[i * n..(i + 1) * n], v),
        }
    }

    fn bound(&self, c: Constraint) -> f64 {
        match c {
            Constraint::BoxLower(i) => self.lb[i],
            Constraint::BoxUpper(i) => -self.ub[i],
            Constraint::GeneralLower(i) => self.cl[i],
            Constraint::GeneralUpper(i) => -self.cu[i],
        }
    }

    /// d = J' n_c
    fn project(&mut self, c: Constraint) {
        let n = self.n;
        for k in 0..n {
            let col = &self.j[k * n..(k + 1) * n];
            self.d[k] = match c {
                Constraint::BoxLower(i) => col[i],
                Constraint::BoxUpper(i) => -col[i],
                Constraint::GeneralLower(i) => dot(&self.c[i * n..(i + 1) * n], col),
                Constraint::GeneralUpper(i) => -dot(&self.c[i * n..(i + 1) * n], col),
            };
        }
    }

    fn most_violated(&self) -> Option<(Constraint, f64)> {
        let mut worst: Option<(Constraint, f64)> = None;
        let consider = |c: Constraint, s: f64, worst: &mut Option<(Constraint, f64)>| {
            if s < -VIOLATION_TOL && worst.is_none_or(|(_, w)| s < w) && !self.active.contains(&c) {
                *worst = Some((c, s));
            }
        };
        for i in 0..self.n {
            let xi = self.x[i];
            if self.lb[i].is_finite() {
                consider(Constraint::BoxLower(i), xi - self.lb[i], &mut worst);
            }
            if self.ub[i].is_finite() {
                consider(Constraint::BoxUpper(i), self.ub[i] - xi, &mut worst);
            }
        }
        for i in 0..self.m {
            if !(self.cl[i].is_finite() || self.cu[i].is_finite()) {
                continue;
            }
            let v = dot(&self.c[i * self.n..(i + 1) * self.n], &self.x);
            if self.cl[i].is_finite() {
                consider(Constraint::GeneralLower(i), v - self.cl[i], &mut worst);
            }
            if self.cu[i].is_finite() {
                consider(Constraint::GeneralUpper(i), self.cu[i] - v, &mut worst);
            }
        }
        worst
    }

    /// Solves the QP in place; the solution is in `self.x`.
    pub fn solve(&mut self) -> Result<QpInfo, QpError> {
        let n = self.n;
        self.factor()?;
        // x = -H^-1 g = -L'^-1 L^-1 g by two triangular solves.
        for i in 0..n {
            let v = -self.g[i] - dot(&self.l[i * n..i * n + i], &self.x[..i]);
            self.x[i] = v / self.l[i * n + i];
        }
        for i in (0..n).rev() {
            let mut v = self.x[i];
            for k in i + 1..n {
                v -= self.l[k * n + i] * self.x[k];
            }
            self.x[i] = v / self.l[i * n + i];
        }
        self.active.clear();
        self.duals.clear();
        let mut iterations = 0;
        let mut have_j = false;
        while let Some((p, mut slack)) = self.most_violated() {
            if !have_j {
                self.compute_j();
                have_j = true;
            }
            let mut dual_p = 0.0;
            loop {
                iterations += 1;
                if iterations > self.max_iterations {
                    return Err(QpError::IterationLimit(self.max_iterations));
                }
                let q = self.active.len();
                self.project(p);
                // Primal direction z = J2 d2, dual direction r = R^-1 d1.
                self.z.fill(0.0);
                for k in q..n {
                    let dk = self.d[k];
                    axpy(dk, &self.j[k * n..(k + 1) * n], &mut self.z);
                }
                for i in (0..q).rev() {
                    let mut v = self.d[i];
                    for k in i + 1..q {
                        v -= self.r[k * n + i] * self.step[k];
                    }
                    self.step[i] = v / self.r[i * n + i];
                }
                let mut partial = f64::INFINITY;
                let mut drop_at = 0;
                for i in 0..q {
                    if self.step[i] > 0.0 {
                        let ratio = self.duals[i] / self.step[i];
                        if ratio < partial {
                            partial = ratio;
                            drop_at = i;
                        }
                    }
                }
                let nz = self.normal_dot(p, &self.z);
                let z_norm2 = dot(&self.z, &self.z);
                let full = if z_norm2 > 1e-30 && nz > 0.0 {
                    -slack / nz
                } else {
                    f64::INFINITY
                };
                let t = partial.min(full);
                if t.is_infinite() {
                    return Err(QpError::Infeasible);
                }
                for i in 0..q {
                    self.duals[i] -= t * self.step[i];
                }
                dual_p += t;
                if full.is_finite() {
                    axpy(t, &self.z, &mut self.x);
                }
                if full <= partial {
                    self.add(p, dual_p);
                    break;
                }
                self.remove(drop_at);
                slack = self.normal_dot(p, &self.x) - self.bound(p);
                if slack >= -VIOLATION_TOL {
                    // A removal can leave p satisfied (degenerate); move on.
                    break;
                }
            }
        }
        Ok(QpInfo {
            iterations,
            active: self.active.len(),
        })
    }

    /// Cholesky H = L L' (row-major L), then J = L^-T column by column from L' J = I.
    fn factor(&mut self) -> Result<(), QpError> {
        let n = self.n;
        let l = &mut self.l;
        for i in 0..n {
            for k in 0..=i {
                let sum = self.h[i * n + k] - dot(&l[i * n..i * n + k], &l[k * n..k * n + k]);
                if i == k {
                    if sum.is_nan() || sum <= 0.0 {
                        return Err(QpError::NotPositiveDefinite);
                    }
                    l[i * n + i] = sum.sqrt();
                } else {
                    l[i * n + k] = sum / l[k * n + k];
                }
            }
        }
        Ok(())
    }

    /// J = L^-T column by column from L' J = I; needed only once a constraint becomes active.
    fn compute_j(&mut self) {
        let n = self.n;
        let l = &self.l;
        // Transpose L into the R buffer (row i of L' = column i of L), then back substitution.
        let lt = &mut self.r;
        for i in 0..n {
            for k in 0..n {
                lt[i * n + k] = if k >= i { l[k * n + i] } else { 0.0 };
            }
        }
        self.j.fill(0.0);
        for c in 0..n {
            let col = &mut self.j[c * n..(c + 1) * n];
            for i in (0..=c).rev() {
                let rhs = if i == c { 1.0 } else { 0.0 };
                let v = rhs - dot(&lt[i * n + i + 1..i * n + c + 1], &col[i + 1..c + 1]);
                col[i] = v / lt[i * n + i];
            }
        }
        self.r.fill(0.0);
    }

    /// Adds constraint `p` with multiplier `dual`: rotate d[q+1..] to zero, R gains column d[..=q].
    fn add(&mut self, p: Constraint, dual: f64) {
        let n = self.n;
        let q = self.active.len();
        for k in (q + 1..n).rev() {
            let (a, b) = (self.d[k - 1], self.d[k]);
            if b == 0.0 {
                continue;
            }
            let h = a.hypot(b);
            let (cs, sn) = (a / h, b / h);
            self.d[k - 1] = h;
            self.d[k] = 0.0;
            rotate_columns(&mut self.j, n, k - 1, k, cs, sn);
        }
        for i in 0..=q {
            self.r[q * n + i] = self.d[i];
        }
        self.active.push(p);
        self.duals.push(dual);
    }

    /// Removes the active constraint at position `at`, restoring R's triangular form.
    fn remove(&mut self, at: usize) {
        let n = self.n;
        let q = self.active.len();
        self.active.remove(at);
        self.duals.remove(at);
        for col in at..q - 1 {
            for i in 0..n {
                self.r[col * n + i] = self.r[(col + 1) * n + i];
            }
        }
        for i in 0..n {
            self.r[(q - 1) * n + i] = 0.0;
        }
        for k in at..q - 1 {
            let (a, b) = (self.r[k * n + k], self.r[k * n + k + 1]);
            if b == 0.0 {
                continue;
            }
            let h = a.hypot(b);
            let (cs, sn) = (a / h, b / h);
            for col in k..q - 1 {
                let (x, y) = (self.r[col * n + k], self.r[col * n + k + 1]);
                self.r[col * n + k] = cs * x + sn * y;
                self.r[col * n + k + 1] = -sn * x + cs * y;
            }
            rotate_columns(&mut self.j, n, k, k + 1, cs, sn);
        }
    }
}

/// J[:, a], J[:, b] <- cs J[:, a] + sn J[:, b], -sn J[:, a] + cs J[:, b]
fn rotate_columns(j: &mut [f64], n: usize, a: usize, b: usize, cs: f64, sn: f64) {
    let (left, right) = j.split_at_mut(b * n);
    let ca = &mut left[a * n..(a + 1) * n];
    let cb = &mut right[..n];
    for (x, y) in ca.iter_mut().zip(cb.iter_mut()) {
        let (u, v) = (*x, *y);
        *x = cs * u + sn * v;
        *y = -sn * u + cs * v;
    }
}

/// Dot product with four independent accumulators (lets the compiler pipeline and vectorise).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            acc[k] += x[k] * y[k];
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

fn axpy(alpha: f64, x: &[f64], y: &mut [f64]) {
    for (yi, xi) in y.iter_mut().zip(x) {
        *yi += alpha * xi;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A random strictly convex QP with a known feasible point.
    fn problem() -> impl Strategy<Value = DenseQp> {
        (1usize..12, 0usize..10).prop_flat_map(|(n, m)| {
            (
                proptest::collection::vec(-1.0f64..1.0, n * n),
                proptest::collection::vec(-5.0f64..5.0, n),
                proptest::collection::vec(-1.0f64..1.0, n),
                proptest::collection::vec(0.0f64..1.5, 2 * n),
                proptest::collection::vec(-1.0f64..1.0, m * n),
                proptest::collection::vec(0.0f64..1.0, 2 * m),
                proptest::collection::vec(proptest::bool::ANY, 2 * (n + m)),
            )
                .prop_map(move |(mh, g, feasible, box_gap, c, gen_gap, finite)| {
                    let mut qp = DenseQp::new(n, m);
                    for i in 0..n {
                        for j in 0..n {
                            let v: f64 = (0..n).map(|k| mh[k * n + i] * mh[k * n + j]).sum();
                            qp.h[i * n + j] = v + if i == j { 0.1 } else { 0.0 };
                        }
                    }
                    qp.g = g;
                    for i in 0..n {
                        if finite[2 * i] {
                            qp.lb[i] = feasible[i] - box_gap[2 * i];
                        }
                        if finite[2 * i + 1] {
                            qp.ub[i] = feasible[i] + box_gap[2 * i + 1];
                        }
                    }
                    qp.c = c;
                    for r in 0..m {
                        let v: f64 = (0..n).map(|k| qp.c[r * n + k] * feasible[k]).sum();
                        if finite[2 * n + 2 * r] {
                            qp.cl[r] = v - gen_gap[2 * r];
                        }
                        if finite[2 * n + 2 * r + 1] {
                            qp.cu[r] = v + gen_gap[2 * r + 1];
                        }
                    }
                    qp
                })
        })
    }

    proptest! {
        /// The solution satisfies the KKT conditions (so it is the optimum of the convex QP).
        #[test]
        fn solution_satisfies_kkt(mut qp in problem()) {
            qp.solve().unwrap();
            let (n, m) = (qp.n, qp.m);
            let tol = 1e-7;
            // Primal feasibility.
            for i in 0..n {
                prop_assert!(qp.x[i] >= qp.lb[i] - tol && qp.x[i] <= qp.ub[i] + tol);
            }
            for r in 0..m {
                let v: f64 = (0..n).map(|k| qp.c[r * n + k] * qp.x[k]).sum();
                prop_assert!(v >= qp.cl[r] - tol && v <= qp.cu[r] + tol);
            }
            // Stationarity: H x + g = sum of lambda_i n_i, lambda_i >= 0, active ones tight.
            let mut residual: Vec<f64> = (0..n).map(|i| (0..n).map(|k| qp.h[i * n + k] * qp.x[k]).sum::<f64>() + qp.g[i]).collect();
            let active: Vec<_> = qp.active_set().collect();
            for (is_box, idx, sign, lambda) in active {
                prop_assert!(lambda >= -tol, "negative multiplier {lambda}");
                if is_box {
                    residual[idx] -= sign * lambda;
                    let bound = if sign > 0.0 { qp.lb[idx] } else { qp.ub[idx] };
                    prop_assert!((qp.x[idx] - bound).abs() < tol);
                } else {
                    for k in 0..n {
                        residual[k] -= sign * lambda * qp.c[idx * n + k];
                    }
                }
            }
            let worst = residual.iter().fold(0.0f64, |a, r| a.max(r.abs()));
            prop_assert!(worst < 1e-6, "stationarity residual {worst}");
        }
    }

    #[test]
    fn infeasible_bounds_are_reported() {
        let mut qp = DenseQp::new(1, 1);
        qp.h[0] = 1.0;
        qp.lb[0] = 1.0;
        qp.c[0] = 1.0;
        qp.cu[0] = 0.0;
        assert_eq!(qp.solve(), Err(QpError::Infeasible));
    }
}
