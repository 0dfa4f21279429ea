//! A Sim(3) pose graph over chunks (DA3-Streaming / VGGT-Long's `sim3loop.py`, which uses pypose's LM).
//!
//! Each chunk of a long sequence has its own frame and scale. Node i holds T_i, the similarity taking chunk i's
//! frame to the world; node 0 is the gauge and stays the identity. Sequential edges come from the neighbour
//! alignment (`super::align::robust_align`), loop edges from the loop chunks; the solver spreads the loops'
//! disagreement with the chain over the chain.
//!
//! Solver choice. Two maintained crates were read, at their newest versions on crates.io when this was written:
//! `tiny-solver` 0.18.8 and `factrs` 0.3.0.
//! Neither has a Sim(3) group (tiny-solver: SO3 and SE3 manifolds; factrs: SO2, SO3, SE2, SE3, SE23). Both
//! could take one as a custom type (tiny-solver's `Manifold` + `Factor<T: RealField>`, factrs' `Variable` +
//! `MatrixLieGroup`), but the type must then be written a second time, generically over their dual-number
//! autodiff scalars (num-dual), and both build on nalgebra 0.34 and faer 0.23, while this project is on
//! nalgebra 0.33: a second nalgebra, conversions at the boundary, and a large dependency for a problem of at most
//! a few hundred 7-dof nodes. So the module carries its own small Levenberg–Marquardt: central-difference
//! Jacobians of the 7-vector residual, normal equations assembled only in the blocks the edges touch, and a
//! block-sparse Cholesky (natural order, fill created as it appears: a chain with a few loops stays nearly
//! banded).

use super::align::{Sim3, Vector7};
use anyhow::{bail, ensure, Result};
use nalgebra::{Cholesky, SMatrix};
use std::collections::BTreeMap;

type Matrix7 = SMatrix<f64, 7, 7>;

/// One relative measurement between two chunks.
///
/// Convention: `measurement` Z_ij maps chunk j's frame into chunk i's frame (i = `from`, j = `to`), so that
/// ideally Z_ij = T_i⁻¹ ∘ T_j. That is exactly what `robust_align(src = chunk j's overlap points, dst = chunk i's)`
/// returns. The residual is r_ij = log(Z_ij⁻¹ ∘ T_i⁻¹ ∘ T_j) in the chart of [`Sim3::log`] (rotation vector,
/// translation in chunk j's units, log-scale).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Edge {
    pub from: usize,
    pub to: usize,
    pub measurement: Sim3,
    /// the diagonal of the information matrix, 1/σ² per residual component `[ω, t, σ]`. With 1/σ² the robust
    /// kernel's threshold is in standard deviations; with the default ones it is in radians, chunk-j units and
    /// log-scale at once.
    pub information: Vector7,
    /// whether [`LmOptions::kernel`] applies to this edge (loop closures: yes; the trusted chain: no)
    pub robust: bool,
}

impl Edge {
    /// A chain edge: unit information, not robustified.
    pub fn sequential(from: usize, to: usize, measurement: Sim3) -> Edge {
        Edge { from, to, measurement, information: Vector7::repeat(1.0), robust: false }
    }

    /// A loop-closure edge: unit information, under the robust kernel.
    pub fn loop_closure(from: usize, to: usize, measurement: Sim3) -> Edge {
        Edge { robust: true, ..Edge::sequential(from, to, measurement) }
    }

    /// The same information `weight` on every component.
    pub fn with_weight(self, weight: f64) -> Edge {
        Edge { information: Vector7::repeat(weight), ..self }
    }

    pub fn with_information(self, information: Vector7) -> Edge {
        Edge { information, ..self }
    }

    /// r = log(Z⁻¹ ∘ T_from⁻¹ ∘ T_to), unweighted.
    pub fn residual(&self, t_from: &Sim3, t_to: &Sim3) -> Vector7 {
        relative_error(&self.measurement.inverse(), t_from, t_to)
    }

    fn check(&self, index: usize, nodes: usize) -> Result<()> {
        ensure!(
            self.from < nodes && self.to < nodes,
            "pose graph: edge {index} joins nodes {} and {}, but there are {nodes} nodes",
            self.from,
            self.to
        );
        ensure!(self.from != self.to, "pose graph: edge {index} joins node {} to itself", self.from);
        if let Err(e) = self.measurement.check() {
            bail!("pose graph: edge {index} has a bad measurement: {e}");
        }
        ensure!(
            self.information.iter().all(|v| v.is_finite() && *v >= 0.0) && self.information.amax() > 0.0,
            "pose graph: edge {index} information {:?} must be finite, >= 0 and not all zero",
            self.information.as_slice()
        );
        Ok(())
    }
}

/// log(Z⁻¹ ∘ T_i⁻¹ ∘ T_j) with Z⁻¹ given.
fn relative_error(z_inv: &Sim3, t_i: &Sim3, t_j: &Sim3) -> Vector7 {
    z_inv.compose(&t_i.inverse()).compose(t_j).log()
}

/// A robust loss ρ(s) of the squared weighted residual norm s = ‖√Λ ⊙ r‖².
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RobustKernel {
    /// ρ(s) = s
    None,
    /// quadratic up to ‖e‖ = delta, linear beyond: bounded influence, but a wrong edge still pulls with force delta
    /// however wrong it is, so against a wrong loop it helps little (the tests measure it); prefer Cauchy
    Huber { delta: f64 },
    /// ρ(s) = c²·ln(1 + s/c²): the influence falls like c²/‖e‖, so a grossly wrong edge barely pulls. It also
    /// stops pulling for a true loop whose residual at the start is many c, so c must exceed the drift that
    /// true loops show (in the edges' information units).
    Cauchy { c: f64 },
}

impl RobustKernel {
    fn rho(&self, s: f64) -> f64 {
        match *self {
            RobustKernel::None => s,
            RobustKernel::Huber { delta } if s > delta * delta => 2.0 * delta * s.sqrt() - delta * delta,
            RobustKernel::Huber { .. } => s,
            RobustKernel::Cauchy { c } => c * c * (s / (c * c)).ln_1p(),
        }
    }

    /// ρ'(s), the IRLS weight of an edge.
    fn weight(&self, s: f64) -> f64 {
        match *self {
            RobustKernel::None => 1.0,
            RobustKernel::Huber { delta } if s > delta * delta => delta / s.sqrt(),
            RobustKernel::Huber { .. } => 1.0,
            RobustKernel::Cauchy { c } => 1.0 / (1.0 + s / (c * c)),
        }
    }

    fn check(&self) -> Result<()> {
        let p = match *self {
            RobustKernel::None => return Ok(()),
            RobustKernel::Huber { delta } => delta,
            RobustKernel::Cauchy { c } => c,
        };
        ensure!(p.is_finite() && p > 0.0, "pose graph: robust kernel {self:?} needs a positive finite parameter");
        Ok(())
    }
}

/// Levenberg–Marquardt settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LmOptions {
    /// damped linear solves at most, accepted steps or not (pypose's loop runs 30 iterations; this LM usually
    /// stops well before)
    pub max_iterations: usize,
    /// applied to edges with `robust == true` only; None by default (pypose parity). A useful threshold depends
    /// on the edges' information (see [`RobustKernel::Cauchy`]).
    pub kernel: RobustKernel,
    /// robust edges whose IRLS weight ρ' ends below this are dropped and the graph solved again (0 turns it off;
    /// the default 0.1 is a residual beyond 3c under Cauchy, 10δ under Huber; it never fires without a kernel)
    pub reject_weight: f64,
    /// the first damping, relative to diag(JᵀJ) (Marquardt scaling)
    pub initial_lambda: f64,
    /// stop when a step's relative cost decrease, or its largest component, falls below this
    pub tolerance: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        LmOptions {
            max_iterations: 50,
            kernel: RobustKernel::None,
            reject_weight: 0.1,
            initial_lambda: 1e-4,
            tolerance: 1e-12,
        }
    }
}

/// What [`optimise`] found.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseGraphReport {
    /// T_i, chunk i's frame → world; `nodes[0]` is the identity
    pub nodes: Vec<Sim3>,
    /// Σ ρ(‖√Λ ⊙ r‖²) over the edges at the start (after moving node 0 to the identity) and at the end
    pub initial_cost: f64,
    pub final_cost: f64,
    /// damped linear solves, over both solves when edges were rejected
    pub iterations: usize,
    /// whether a tolerance stopped it rather than `max_iterations`
    pub converged: bool,
    /// ‖√Λ ⊙ r‖ per edge at the final nodes, in the order of the edges
    pub edge_residuals: Vec<f64>,
    /// ρ'(s) per edge at the final nodes: 1 for a non-robust edge, 0 for a rejected one
    pub edge_weights: Vec<f64>,
    /// the robust edges dropped for the second solve (see [`optimise`]), in edge order
    pub rejected: Vec<usize>,
}

/// Poses along a chain of sequential measurements: T_0 = I, T_{k+1} = T_k ∘ Z_{k,k+1}. The usual initial guess.
pub fn chain(sequential: &[Sim3]) -> Vec<Sim3> {
    let mut nodes = vec![Sim3::identity()];
    for z in sequential {
        let last = nodes[nodes.len() - 1];
        nodes.push(last.compose(z));
    }
    nodes
}

/// An edge with what the solver keeps re-using.
#[derive(Clone)]
struct Prepared {
    from: usize,
    to: usize,
    z_inv: Sim3,
    sqrt_info: Vector7,
    robust: bool,
}

impl Prepared {
    fn new(e: &Edge) -> Prepared {
        Prepared {
            from: e.from,
            to: e.to,
            z_inv: e.measurement.inverse(),
            sqrt_info: e.information.map(f64::sqrt),
            robust: e.robust,
        }
    }

    fn weighted_residual(&self, nodes: &[Sim3]) -> Vector7 {
        self.weighted(&nodes[self.from], &nodes[self.to])
    }

    fn weighted(&self, t_i: &Sim3, t_j: &Sim3) -> Vector7 {
        relative_error(&self.z_inv, t_i, t_j).component_mul(&self.sqrt_info)
    }

    fn kernel<'a>(&self, kernel: &'a RobustKernel) -> &'a RobustKernel {
        if self.robust {
            kernel
        } else {
            &RobustKernel::None
        }
    }

    /// ∂e/∂δ_from and ∂e/∂δ_to for the right updates T ← T ∘ exp(δ), by central differences.
    fn jacobians(&self, nodes: &[Sim3]) -> (Matrix7, Matrix7) {
        const H: f64 = 1e-6;
        let (t_i, t_j) = (&nodes[self.from], &nodes[self.to]);
        let mut j_i = Matrix7::zeros();
        let mut j_j = Matrix7::zeros();
        for k in 0..7 {
            let mut d = Vector7::zeros();
            d[k] = H;
            let (plus, minus) = (Sim3::exp(&d), Sim3::exp(&-d));
            let col_i =
                (self.weighted(&t_i.compose(&plus), t_j) - self.weighted(&t_i.compose(&minus), t_j)) / (2.0 * H);
            let col_j =
                (self.weighted(t_i, &t_j.compose(&plus)) - self.weighted(t_i, &t_j.compose(&minus))) / (2.0 * H);
            j_i.set_column(k, &col_i);
            j_j.set_column(k, &col_j);
        }
        (j_i, j_j)
    }
}

fn total_cost(nodes: &[Sim3], edges: &[Prepared], kernel: &RobustKernel) -> f64 {
    edges.iter().map(|e| e.kernel(kernel).rho(e.weighted_residual(nodes).norm_squared())).sum()
}

/// A symmetric block matrix by columns: `cols[c]` maps a row r ≥ c to the 7×7 block (r, c).
type BlockLower = Vec<BTreeMap<usize, Matrix7>>;

/// Gauss–Newton normal equations of the (IRLS-weighted) cost over the free nodes 1..N (block k = node k + 1).
struct Normal {
    h: BlockLower,
    g: Vec<Vector7>,
}

fn linearise(nodes: &[Sim3], edges: &[Prepared], kernel: &RobustKernel) -> Normal {
    let free = nodes.len() - 1;
    let mut h: BlockLower = vec![BTreeMap::new(); free];
    let mut g = vec![Vector7::zeros(); free];
    for e in edges {
        let r = e.weighted_residual(nodes);
        let w = e.kernel(kernel).weight(r.norm_squared());
        let (j_from, j_to) = e.jacobians(nodes);
        // node 0 is fixed: its Jacobian drops out
        let blocks: Vec<(usize, Matrix7)> =
            [(e.from, j_from), (e.to, j_to)].into_iter().filter(|(n, _)| *n > 0).map(|(n, j)| (n - 1, j)).collect();
        for (a, ja) in &blocks {
            g[*a] += w * ja.transpose() * r;
            for (b, jb) in &blocks {
                if a >= b {
                    *h[*b].entry(*a).or_insert_with(Matrix7::zeros) += w * ja.transpose() * jb;
                }
            }
        }
    }
    Normal { h, g }
}

/// Factors a symmetric positive-definite block matrix as L·Lᵀ in place (right-looking, fill blocks created as
/// they appear); `None` when it is not positive definite.
fn block_cholesky(mut a: BlockLower) -> Option<BlockLower> {
    let n = a.len();
    for k in 0..n {
        let diag = a[k].remove(&k)?;
        let l_kk = Cholesky::new(diag)?.l();
        // L_ik = A_ik · L_kk⁻ᵀ, i.e. L_ikᵀ = L_kk⁻¹ · A_ikᵀ
        let mut below: Vec<(usize, Matrix7)> = Vec::with_capacity(a[k].len());
        for (&i, a_ik) in &a[k] {
            below.push((i, l_kk.solve_lower_triangular(&a_ik.transpose())?.transpose()));
        }
        for (p, (j, l_jk)) in below.iter().enumerate() {
            for (i, l_ik) in &below[p..] {
                *a[*j].entry(*i).or_insert_with(Matrix7::zeros) -= l_ik * l_jk.transpose();
            }
        }
        a[k] = below.into_iter().collect();
        a[k].insert(k, l_kk);
    }
    Some(a)
}

/// Solves L·Lᵀ·x = b with the factor of [`block_cholesky`].
fn block_solve(l: &BlockLower, b: &[Vector7]) -> Option<Vec<Vector7>> {
    let mut y = b.to_vec();
    for k in 0..l.len() {
        let yk = l[k].get(&k)?.solve_lower_triangular(&y[k])?;
        for (&i, l_ik) in l[k].range(k + 1..) {
            y[i] -= l_ik * yk;
        }
        y[k] = yk;
    }
    for k in (0..l.len()).rev() {
        let mut rhs = y[k];
        for (&i, l_ik) in l[k].range(k + 1..) {
            rhs -= l_ik.transpose() * y[i];
        }
        y[k] = l[k].get(&k)?.transpose().solve_upper_triangular(&rhs)?;
    }
    Some(y)
}

/// Marquardt's damping diag(H), floored so that a component no edge constrains still gets a (tiny) spring.
fn damping(h: &BlockLower) -> Vec<Vector7> {
    let diag: Vec<Vector7> =
        h.iter().enumerate().map(|(k, c)| c.get(&k).map_or(Vector7::zeros(), |b| b.diagonal())).collect();
    let floor = 1e-9 * diag.iter().map(|d| d.amax()).fold(1.0, f64::max);
    diag.into_iter().map(|d| d.map(|v| v.max(floor))).collect()
}

/// (H + λ·D)·h = −g, or `None` when the damped matrix is not positive definite.
fn damped_step(normal: &Normal, d: &[Vector7], lambda: f64) -> Option<Vec<Vector7>> {
    let mut a = normal.h.clone();
    for (k, dk) in d.iter().enumerate() {
        let block = a[k].entry(k).or_insert_with(Matrix7::zeros);
        for c in 0..7 {
            block[(c, c)] += lambda * dk[c];
        }
    }
    let neg_g: Vec<Vector7> = normal.g.iter().map(|g| -g).collect();
    block_solve(&block_cholesky(a)?, &neg_g)
}

/// T_k ← T_k ∘ exp(δ_k) for the free nodes.
fn retract(nodes: &[Sim3], step: &[Vector7]) -> Vec<Sim3> {
    let mut out = nodes.to_vec();
    for (node, d) in out.iter_mut().skip(1).zip(step) {
        *node = node.compose(&Sim3::exp(d));
    }
    out
}

/// The cost decrease the damped model promises for a step: hᵀ(λ·D·h − g) (for Σρ, twice the ½-model's).
fn predicted_decrease(normal: &Normal, d: &[Vector7], lambda: f64, step: &[Vector7]) -> f64 {
    step.iter().zip(d).zip(&normal.g).map(|((h, dk), g)| h.dot(&(lambda * dk.component_mul(h) - g))).sum()
}

/// Rejects graphs whose nodes do not all hang together with node 0 (their poses would be undetermined).
fn check_connected(nodes: usize, edges: impl Iterator<Item = (usize, usize)>) -> Result<()> {
    let mut parent: Vec<usize> = (0..nodes).collect();
    fn root(parent: &mut [usize], mut x: usize) -> usize {
        while parent[x] != x {
            parent[x] = parent[parent[x]];
            x = parent[x];
        }
        x
    }
    for (from, to) in edges {
        let (a, b) = (root(&mut parent, from), root(&mut parent, to));
        parent[a] = b;
    }
    let gauge = root(&mut parent, 0);
    if let Some(k) = (1..nodes).find(|&k| root(&mut parent, k) != gauge) {
        bail!("pose graph: node {k} is not connected to node 0 by any chain of edges");
    }
    Ok(())
}

fn check_inputs(initial: &[Sim3], edges: &[Edge], opts: &LmOptions) -> Result<()> {
    ensure!(!initial.is_empty(), "pose graph: no nodes");
    for (k, t) in initial.iter().enumerate() {
        if let Err(e) = t.check() {
            bail!("pose graph: initial node {k} is not a similarity: {e}");
        }
    }
    for (k, e) in edges.iter().enumerate() {
        e.check(k, initial.len())?;
    }
    opts.kernel.check()?;
    ensure!(
        opts.initial_lambda.is_finite() && opts.initial_lambda > 0.0,
        "pose graph: initial_lambda {} must be positive",
        opts.initial_lambda
    );
    ensure!(
        opts.tolerance.is_finite() && opts.tolerance >= 0.0,
        "pose graph: tolerance {} must be >= 0",
        opts.tolerance
    );
    ensure!(
        (0.0..1.0).contains(&opts.reject_weight),
        "pose graph: reject_weight {} must be in [0, 1)",
        opts.reject_weight
    );
    check_connected(initial.len(), edges.iter().map(|e| (e.from, e.to)))
}

/// What one Levenberg–Marquardt run ends with.
struct Solve {
    nodes: Vec<Sim3>,
    cost: f64,
    iterations: usize,
    converged: bool,
}

/// Levenberg–Marquardt from `nodes` (node 0 held): IRLS-weighted Gauss–Newton normal equations, Marquardt
/// damping λ·diag(JᵀJ), Nielsen's λ update, and a stop on a tiny step or a tiny relative cost decrease.
fn levenberg_marquardt(mut nodes: Vec<Sim3>, edges: &[Prepared], opts: &LmOptions) -> Solve {
    let kernel = &opts.kernel;
    let mut cost = total_cost(&nodes, edges, kernel);
    let (mut lambda, mut nu) = (opts.initial_lambda, 2.0);
    let mut linear: Option<(Normal, Vec<Vector7>)> = None;
    let mut iterations = 0;
    let done = |nodes, cost, iterations, converged| Solve { nodes, cost, iterations, converged };
    while iterations < opts.max_iterations {
        if nodes.len() == 1 || cost <= f64::MIN_POSITIVE {
            return done(nodes, cost, iterations, true);
        }
        let (normal, d) = linear.get_or_insert_with(|| {
            let normal = linearise(&nodes, edges, kernel);
            let d = damping(&normal.h);
            (normal, d)
        });
        iterations += 1;
        let Some(step) = damped_step(normal, d, lambda) else {
            (lambda, nu) = (lambda * nu, nu * 2.0);
            continue;
        };
        if step.iter().map(|h| h.amax()).fold(0.0, f64::max) <= opts.tolerance {
            return done(nodes, cost, iterations, true);
        }
        let candidate = retract(&nodes, &step);
        let new_cost = total_cost(&candidate, edges, kernel);
        let predicted = predicted_decrease(normal, d, lambda, &step);
        let gain = (cost - new_cost) / predicted;
        if !(predicted > 0.0 && gain > 0.0 && new_cost.is_finite()) {
            (lambda, nu) = (lambda * nu, nu * 2.0);
            continue;
        }
        let small = cost - new_cost <= opts.tolerance * cost;
        (nodes, cost, linear) = (candidate, new_cost, None);
        (lambda, nu) = (lambda * (1.0 / 3.0f64).max(1.0 - (2.0 * gain - 1.0).powi(3)), 2.0);
        if small {
            return done(nodes, cost, iterations, true);
        }
    }
    done(nodes, cost, iterations, false)
}

fn edge_weights(nodes: &[Sim3], edges: &[Prepared], kernel: &RobustKernel) -> Vec<f64> {
    edges.iter().map(|e| e.kernel(kernel).weight(e.weighted_residual(nodes).norm_squared())).collect()
}

/// The robust edges the first solve all but ignored (weight below `reject_weight`), unless dropping them would
/// cut a node off node 0.
fn rejected_edges(nodes: &[Sim3], edges: &[Prepared], opts: &LmOptions) -> Vec<usize> {
    let weights = edge_weights(nodes, edges, &opts.kernel);
    let rejected: Vec<usize> =
        (0..edges.len()).filter(|&k| edges[k].robust && weights[k] < opts.reject_weight).collect();
    let kept = (0..edges.len()).filter(|k| !rejected.contains(k)).map(|k| (edges[k].from, edges[k].to));
    if check_connected(nodes.len(), kept).is_ok() {
        rejected
    } else {
        Vec::new()
    }
}

/// Least-squares poses for the graph: minimises Σ ρ_e(‖√Λ_e ⊙ r_e‖²) over T_1..T_{N−1} by Levenberg–Marquardt
/// with right updates T ← T ∘ exp(δ), node 0 held at the identity.
///
/// The cost only sees relative poses T_i⁻¹ ∘ T_j, so an `initial[0]` other than the identity is first moved
/// there, every node with it (T_k ← T_0⁻¹ ∘ T_k); the answer is in node 0's frame.
///
/// A robust kernel bounds a wrong loop's pull but does not remove it (with Cauchy the chain still bends by about
/// n·c²/‖e‖ in all). So robust edges whose final weight is below [`LmOptions::reject_weight`] are dropped and the
/// graph is solved again, from the same start, without them; `final_cost` is then that of the kept edges.
pub fn optimise(initial: &[Sim3], edges: &[Edge], opts: &LmOptions) -> Result<PoseGraphReport> {
    check_inputs(initial, edges, opts)?;
    let gauge = initial[0].inverse();
    let mut start: Vec<Sim3> = initial.iter().map(|t| gauge.compose(t)).collect();
    start[0] = Sim3::identity();
    let prepared: Vec<Prepared> = edges.iter().map(Prepared::new).collect();
    let initial_cost = total_cost(&start, &prepared, &opts.kernel);
    let first = levenberg_marquardt(start.clone(), &prepared, opts);
    let rejected = rejected_edges(&first.nodes, &prepared, opts);
    let solve = if rejected.is_empty() {
        first
    } else {
        let kept: Vec<Prepared> =
            prepared.iter().enumerate().filter(|(k, _)| !rejected.contains(k)).map(|(_, e)| e.clone()).collect();
        let second = levenberg_marquardt(start, &kept, opts);
        Solve { iterations: first.iterations + second.iterations, ..second }
    };
    let mut weights = edge_weights(&solve.nodes, &prepared, &opts.kernel);
    for &k in &rejected {
        weights[k] = 0.0;
    }
    Ok(PoseGraphReport {
        edge_residuals: prepared.iter().map(|e| e.weighted_residual(&solve.nodes).norm()).collect(),
        edge_weights: weights,
        rejected,
        initial_cost,
        final_cost: solve.cost,
        iterations: solve.iterations,
        converged: solve.converged,
        nodes: solve.nodes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    use crate::stream::test_rng::TestRng;

    fn xi(v: [f64; 7]) -> Vector7 {
        Vector7::from_column_slice(&v)
    }

    /// ‖log(a⁻¹ ∘ b)‖: rotation (rad), translation and log-scale apart at once.
    fn distance(a: &Sim3, b: &Sim3) -> f64 {
        a.inverse().compose(b).log().norm()
    }

    /// n chunk poses around a circle of radius 3, turning with it, bobbing, each with its own scale; node 0 is
    /// the identity.
    fn circle(n: usize) -> Vec<Sim3> {
        (0..n)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / n as f64;
                Sim3::exp(&xi([0.0, a, 0.0, 3.0 * a.sin(), 0.2 * (2.0 * a).sin(), 3.0 - 3.0 * a.cos(), 0.3 * a.sin()]))
            })
            .collect()
    }

    fn relative(t: &[Sim3], i: usize, j: usize) -> Sim3 {
        t[i].inverse().compose(&t[j])
    }

    fn sequential_edges(t: &[Sim3], bias: &Sim3) -> Vec<Edge> {
        (0..t.len() - 1).map(|k| Edge::sequential(k, k + 1, relative(t, k, k + 1).compose(bias))).collect()
    }

    #[test]
    fn exact_loop_is_recovered_from_a_perturbed_start() {
        let truth = circle(8);
        let mut edges = sequential_edges(&truth, &Sim3::identity());
        edges.push(Edge::loop_closure(7, 0, relative(&truth, 7, 0)));
        edges.push(Edge::loop_closure(2, 6, relative(&truth, 2, 6)));
        let mut rng = TestRng::new(11);
        let start: Vec<Sim3> = truth
            .iter()
            .enumerate()
            .map(|(k, t)| if k == 0 { *t } else { t.compose(&Sim3::exp(&rng.vec7(0.1))) })
            .collect();
        let report = optimise(&start, &edges, &LmOptions::default()).unwrap();
        assert!(report.converged && report.initial_cost > 1e-3, "{report:?}");
        assert!(report.final_cost < 1e-20, "final cost {}", report.final_cost);
        for (k, (got, want)) in report.nodes.iter().zip(&truth).enumerate() {
            assert!(distance(got, want) < 1e-9, "node {k} off by {}", distance(got, want));
        }
        assert!(report.edge_residuals.iter().all(|r| *r < 1e-9));
        assert_eq!(report.nodes[0], Sim3::identity());
    }

    /// A chain whose every sequential edge carries the same small rotation / translation / scale bias, closed by
    /// one accurate loop edge: the end node's error must shrink by a large factor (the loop spreads the drift
    /// over 12 edges instead of leaving it all at the end).
    #[test]
    fn accurate_loop_cuts_the_drift_of_a_biased_chain() {
        let truth = circle(12);
        let bias = Sim3::exp(&xi([0.01, 0.015, -0.01, 0.02, -0.01, 0.03, 0.01]));
        let mut edges = sequential_edges(&truth, &bias);
        edges.push(Edge::loop_closure(0, 11, relative(&truth, 0, 11)));
        let start = chain(&edges[..11].iter().map(|e| e.measurement).collect::<Vec<_>>());
        let before = distance(&start[11], &truth[11]);
        for kernel in [RobustKernel::None, RobustKernel::Cauchy { c: 0.1 }] {
            let report = optimise(&start, &edges, &LmOptions { kernel, ..Default::default() }).unwrap();
            let after = distance(&report.nodes[11], &truth[11]);
            eprintln!(
                "{kernel:?}: end error {before:.4} -> {after:.5} ({:.1}x), {} iterations",
                before / after,
                report.iterations
            );
            assert!(report.converged);
            assert!(before > 0.2 && after * 5.0 <= before, "{kernel:?}: end error {before} -> {after}");
            assert!(report.final_cost < report.initial_cost);
        }
    }

    /// One grossly wrong loop edge on an accurate chain. Without a kernel it bends the whole chain; the Cauchy
    /// kernel alone bounds the damage (the edge's weight falls near zero) and the rejection pass then removes
    /// the edge, so the nodes come back to the chain's poses.
    #[test]
    fn robust_kernel_shrugs_off_a_wrong_loop() {
        let truth = circle(12);
        let mut edges = sequential_edges(&truth, &Sim3::identity());
        let wrong = relative(&truth, 0, 11).compose(&Sim3::exp(&xi([0.8, -0.5, 0.3, 3.0, -2.0, 1.0, 0.7])));
        edges.push(Edge::loop_closure(0, 11, wrong));
        let start = chain(&edges[..11].iter().map(|e| e.measurement).collect::<Vec<_>>());
        let worst = |nodes: &[Sim3]| nodes.iter().zip(&truth).map(|(a, b)| distance(a, b)).fold(0.0, f64::max);
        let cauchy = RobustKernel::Cauchy { c: 0.1 };
        let run = |kernel, reject_weight| {
            optimise(&start, &edges, &LmOptions { kernel, reject_weight, ..Default::default() }).unwrap()
        };
        let plain = run(RobustKernel::None, 0.1);
        let kernel_only = run(cauchy, 0.0);
        let robust = run(cauchy, 0.1);
        let huber = run(RobustKernel::Huber { delta: 0.1 }, 0.0);
        let (w_plain, w_kernel, w_robust) = (worst(&plain.nodes), worst(&kernel_only.nodes), worst(&robust.nodes));
        eprintln!(
            "worst node error: plain {w_plain:.4}, huber {:.4}, cauchy {w_kernel:.4} (loop weight {:.1e}), + rejection {w_robust:.1e}",
            worst(&huber.nodes),
            kernel_only.edge_weights[11]
        );
        assert!(w_plain > 2.0 && plain.rejected.is_empty(), "plain {w_plain}");
        // Huber's pull stays δ however wrong the edge: it barely helps; Cauchy's fades
        assert!(worst(&huber.nodes) < w_plain && w_kernel < 0.2 * w_plain);
        assert!(kernel_only.edge_weights[11] < 0.01 && kernel_only.edge_weights[..11].iter().all(|w| *w == 1.0));
        assert_eq!(robust.rejected, vec![11]);
        assert!(w_robust < 1e-9, "with the edge rejected the chain should be exact: {w_robust}");
        assert_eq!(robust.edge_weights[11], 0.0);
    }

    #[test]
    fn gauge_node_zero_stays_identity() {
        let truth = circle(5);
        let mut edges = sequential_edges(&truth, &Sim3::identity());
        edges.push(Edge::loop_closure(4, 0, relative(&truth, 4, 0)));
        // all nodes moved by the same similarity: node 0 is not the identity at the start
        let offset = Sim3::exp(&xi([0.3, 0.2, -0.1, 5.0, 1.0, -2.0, 0.5]));
        let start: Vec<Sim3> = truth.iter().map(|t| offset.compose(t)).collect();
        let report = optimise(&start, &edges, &LmOptions::default()).unwrap();
        assert_eq!(report.nodes[0], Sim3::identity());
        assert!(report.nodes.iter().zip(&truth).all(|(a, b)| distance(a, b) < 1e-9));
        // a single node and no edge: nothing to solve
        let single = optimise(&[Sim3::identity()], &[], &LmOptions::default()).unwrap();
        assert!(single.converged && single.nodes == vec![Sim3::identity()] && single.final_cost == 0.0);
    }

    #[test]
    fn bad_graphs_give_clear_errors() {
        let nodes = vec![Sim3::identity(); 3];
        let id = Sim3::identity();
        let msg = |edges: &[Edge]| format!("{:#}", optimise(&nodes, edges, &LmOptions::default()).unwrap_err());
        assert!(msg(&[Edge::sequential(0, 1, id), Edge::sequential(1, 3, id)]).contains("there are 3 nodes"));
        assert!(msg(&[Edge::sequential(1, 1, id)]).contains("to itself"));
        assert!(msg(&[Edge::sequential(0, 1, id)]).contains("node 2 is not connected"));
        assert!(
            msg(&[Edge::sequential(0, 1, id), Edge::sequential(1, 2, id).with_weight(-1.0)]).contains("information")
        );
        let bad = Sim3 { scale: 0.0, ..id };
        assert!(msg(&[Edge::sequential(0, 1, bad), Edge::sequential(1, 2, id)]).contains("bad measurement"));
        assert!(optimise(&[], &[], &LmOptions::default()).is_err());
        let opts = LmOptions { kernel: RobustKernel::Cauchy { c: -1.0 }, ..Default::default() };
        assert!(optimise(&nodes, &[Edge::sequential(0, 1, id), Edge::sequential(1, 2, id)], &opts).is_err());
    }

    #[test]
    fn block_cholesky_matches_a_dense_solve() {
        // a chain of 9 blocks with two long loops (fill-in), random SPD blocks
        let n = 9;
        let mut rng = TestRng::new(5);
        let mut dense = DMatrix::<f64>::zeros(7 * n, 7 * n);
        let mut pairs: Vec<(usize, usize)> = (0..n - 1).map(|k| (k, k + 1)).collect();
        pairs.extend([(0, 8), (2, 6)]);
        for (a, b) in pairs {
            let j = DMatrix::from_fn(7, 14, |_, _| rng.normal());
            let jtj = j.transpose() * &j;
            for (p, q) in [(a, a), (a, b), (b, a), (b, b)] {
                let (sp, sq) = (if p == a { 0 } else { 7 }, if q == a { 0 } else { 7 });
                let mut view = dense.view_mut((7 * p, 7 * q), (7, 7));
                view += jtj.view((sp, sq), (7, 7));
            }
        }
        dense += DMatrix::identity(7 * n, 7 * n) * 0.1;
        let blocks: BlockLower = (0..n)
            .map(|c| {
                (c..n)
                    .map(|r| (r, dense.fixed_view::<7, 7>(7 * r, 7 * c).into_owned()))
                    .filter(|(_, block)| block.amax() > 0.0)
                    .collect()
            })
            .collect();
        let b: Vec<Vector7> = (0..n).map(|_| rng.vec7(1.0)).collect();
        let x = block_solve(&block_cholesky(blocks).unwrap(), &b).unwrap();
        let b_dense = DVector::from_iterator(7 * n, b.iter().flat_map(|v| v.iter().copied()));
        let want = dense.cholesky().unwrap().solve(&b_dense);
        let got = DVector::from_iterator(7 * n, x.iter().flat_map(|v| v.iter().copied()));
        assert!((got - want).amax() < 1e-9);
    }

    /// 200 chunks with 10 loops: the block-sparse solve keeps this well under a second in a debug build.
    #[test]
    fn two_hundred_nodes_solve_quickly() {
        let n = 200;
        let truth: Vec<Sim3> = (0..n)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / 50.0;
                Sim3::exp(&xi([0.0, a, 0.0, 5.0 * a.sin(), 0.01 * k as f64, 5.0 - 5.0 * a.cos(), 0.1 * a.sin()]))
            })
            .collect();
        let mut rng = TestRng::new(9);
        let mut edges: Vec<Edge> = (0..n - 1)
            .map(|k| Edge::sequential(k, k + 1, relative(&truth, k, k + 1).compose(&Sim3::exp(&rng.vec7(0.002)))))
            .collect();
        for k in 0..10 {
            let (i, j) = (10 + 17 * k, 60 + 13 * k);
            edges.push(Edge::loop_closure(i, j, relative(&truth, i, j)));
        }
        let start = chain(&edges[..n - 1].iter().map(|e| e.measurement).collect::<Vec<_>>());
        let clock = std::time::Instant::now();
        let report = optimise(&start, &edges, &LmOptions::default()).unwrap();
        eprintln!(
            "200 nodes: {:?}, {} iterations, cost {:.3e} -> {:.3e}",
            clock.elapsed(),
            report.iterations,
            report.initial_cost,
            report.final_cost
        );
        assert!(report.converged && report.final_cost < 0.1 * report.initial_cost);
    }
}
