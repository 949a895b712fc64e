//! The sensor network: an undirected graph, symmetric doubly-stochastic consensus weights `W`,
//! and fixed per-directed-link delays `tau_ij` (paper section II-C, docs/design.md §2).

use nalgebra::DMatrix;
use thiserror::Error;

/// A problem with the network description.
#[derive(Debug, Error, PartialEq)]
pub enum NetworkError {
    #[error("the network needs at least 2 sensors, got {0}")]
    TooFewSensors(usize),
    #[error("edge [{0}, {1}] names a sensor that does not exist (sensors are 0..{2})")]
    MissingSensor(usize, usize, usize),
    #[error("edge [{0}, {0}] is a self-loop; a sensor's own estimate is not a link")]
    SelfLoop(usize),
    #[error("edge [{0}, {1}] is listed more than once")]
    DuplicateEdge(usize, usize),
    #[error("the graph is disconnected: sensors {0:?} cannot reach sensor 0")]
    Disconnected(Vec<usize>),
    #[error("weights: matrix must be {n} x {n}, got {rows} x {cols}")]
    WeightShape { n: usize, rows: usize, cols: usize },
    #[error("weights: w[{i}][{j}] = {a} but w[{j}][{i}] = {b}; the matrix must be symmetric")]
    WeightNotSymmetric { i: usize, j: usize, a: f64, b: f64 },
    #[error("weights: row {i} sums to {sum}, must sum to 1 (row-stochastic)")]
    WeightNotStochastic { i: usize, sum: f64 },
    #[error("weights: w[{i}][{j}] = {w} is negative")]
    WeightNegative { i: usize, j: usize, w: f64 },
    #[error("weights: w[{i}][{j}] = {w} is on a non-edge; only links and the diagonal may carry weight")]
    WeightOnNonEdge { i: usize, j: usize, w: f64 },
    #[error("weights: w[{i}][{j}] = {w} is not a finite number")]
    WeightNotFinite { i: usize, j: usize, w: f64 },
    #[error("delays: link {j} -> {i} has delay {tau}, above taubar = {taubar}")]
    DelayAboveBound { i: usize, j: usize, tau: i64, taubar: usize },
    #[error("delays: link {j} -> {i} has negative delay {tau}")]
    DelayNegative { i: usize, j: usize, tau: i64 },
    #[error("delays: {j} -> {i} is not a link of the graph, it cannot carry a delay")]
    DelayOnNonLink { i: usize, j: usize },
    #[error("delays: matrix must be {n} x {n}, got {rows} x {cols}")]
    DelayShape { n: usize, rows: usize, cols: usize },
}

/// Undirected sensor graph `G` with neighbour sets `N_i` (sorted ascending).
#[derive(Debug, Clone, PartialEq)]
pub struct Graph {
    n: usize,
    edges: Vec<[usize; 2]>,
    neighbors: Vec<Vec<usize>>,
}

impl Graph {
    /// Builds and validates a graph from undirected edges (each `[i, j]` once, any order).
    /// Rejects self-loops, edges to missing sensors, duplicates, and disconnected graphs.
    pub fn new(n: usize, edges: &[[usize; 2]]) -> Result<Self, NetworkError> {
        if n < 2 {
            return Err(NetworkError::TooFewSensors(n));
        }
        let mut neighbors = vec![Vec::new(); n];
        let mut canon: Vec<[usize; 2]> = Vec::with_capacity(edges.len());
        // A set, not a scan of `canon`: a complete graph of thousands of sensors has millions of
        // edges, and the quadratic scan took hours.
        let mut seen = std::collections::HashSet::with_capacity(edges.len());
        for &[a, b] in edges {
            if a >= n || b >= n {
                return Err(NetworkError::MissingSensor(a, b, n));
            }
            if a == b {
                return Err(NetworkError::SelfLoop(a));
            }
            let e = [a.min(b), a.max(b)];
            if !seen.insert(e) {
                return Err(NetworkError::DuplicateEdge(e[0], e[1]));
            }
            canon.push(e);
            neighbors[a].push(b);
            neighbors[b].push(a);
        }
        canon.sort_unstable();
        for nb in &mut neighbors {
            nb.sort_unstable();
        }
        let g = Graph { n, edges: canon, neighbors };
        let unreached = g.unreachable_from_0();
        if !unreached.is_empty() {
            return Err(NetworkError::Disconnected(unreached));
        }
        Ok(g)
    }

    /// The cycle `0 - 1 - ... - (n-1) - 0` (the paper's network).
    pub fn cycle(n: usize) -> Result<Self, NetworkError> {
        if n == 2 {
            return Graph::new(2, &[[0, 1]]);
        }
        let edges: Vec<[usize; 2]> = (0..n).map(|i| [i, (i + 1) % n]).collect();
        Graph::new(n, &edges)
    }

    /// Ring lattice: each sensor linked to the `k` nearest on each side of the ring (`k` is
    /// capped at `n - 1`: beyond it every sensor is linked to every other).
    pub fn ring_lattice(n: usize, k: usize) -> Result<Self, NetworkError> {
        let mut edges = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for i in 0..n {
            for s in 1..=k.min(n.saturating_sub(1)) {
                let j = (i + s) % n;
                let e = [i.min(j), i.max(j)];
                if i != j && seen.insert(e) {
                    edges.push(e);
                }
            }
        }
        Graph::new(n, &edges)
    }

    /// Complete graph.
    pub fn complete(n: usize) -> Result<Self, NetworkError> {
        let mut edges = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                edges.push([i, j]);
            }
        }
        Graph::new(n, &edges)
    }

    /// Random geometric graph: a link between every two sensors closer than `radius`.
    pub fn random_geometric(positions: &[[f64; 3]], radius: f64) -> Result<Self, NetworkError> {
        let n = positions.len();
        let mut edges = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                if distance(&positions[i], &positions[j]) <= radius {
                    edges.push([i, j]);
                }
            }
        }
        Graph::new(n, &edges)
    }

    /// Number of sensors `N`.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Undirected edges `[i, j]` with `i < j`, sorted.
    pub fn edges(&self) -> &[[usize; 2]] {
        &self.edges
    }

    /// Neighbour set `N_i`, sorted ascending.
    pub fn neighbors(&self, i: usize) -> &[usize] {
        &self.neighbors[i]
    }

    /// Whether `i` and `j` are linked.
    pub fn has_edge(&self, i: usize, j: usize) -> bool {
        self.neighbors[i].binary_search(&j).is_ok()
    }

    /// Degree `d_i = |N_i|`.
    pub fn degree(&self, i: usize) -> usize {
        self.neighbors[i].len()
    }

    fn unreachable_from_0(&self) -> Vec<usize> {
        let mut seen = vec![false; self.n];
        let mut stack = vec![0usize];
        seen[0] = true;
        while let Some(v) = stack.pop() {
            for &u in &self.neighbors[v] {
                if !seen[u] {
                    seen[u] = true;
                    stack.push(u);
                }
            }
        }
        (0..self.n).filter(|&i| !seen[i]).collect()
    }
}

/// Euclidean distance between two points.
pub fn distance(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Metropolis-Hastings weights: `w_ij = 1/(1+max(d_i,d_j))` on edges, `w_ii = 1 - sum_j w_ij`
/// (docs/design.md §1). Symmetric and doubly stochastic by construction.
pub fn metropolis_weights(g: &Graph) -> DMatrix<f64> {
    let n = g.n();
    let mut W = DMatrix::zeros(n, n);
    for &[i, j] in g.edges() {
        let w = 1.0 / (1.0 + g.degree(i).max(g.degree(j)) as f64);
        W[(i, j)] = w;
        W[(j, i)] = w;
    }
    for i in 0..n {
        let off: f64 = g.neighbors(i).iter().map(|&j| W[(i, j)]).sum();
        W[(i, i)] = 1.0 - off;
    }
    W
}

/// Checks that `W` is a valid consensus matrix for `g`: finite, non-negative, symmetric,
/// row-stochastic (hence doubly stochastic), zero off the links.
pub fn validate_weights(g: &Graph, W: &DMatrix<f64>) -> Result<(), NetworkError> {
    let n = g.n();
    if W.nrows() != n || W.ncols() != n {
        return Err(NetworkError::WeightShape { n, rows: W.nrows(), cols: W.ncols() });
    }
    const TOL: f64 = 1e-9;
    for i in 0..n {
        for j in 0..n {
            let w = W[(i, j)];
            if !w.is_finite() {
                return Err(NetworkError::WeightNotFinite { i, j, w });
            }
            if w < 0.0 {
                return Err(NetworkError::WeightNegative { i, j, w });
            }
            if i != j && w != 0.0 && !g.has_edge(i, j) {
                return Err(NetworkError::WeightOnNonEdge { i, j, w });
            }
            if (w - W[(j, i)]).abs() > TOL {
                return Err(NetworkError::WeightNotSymmetric { i, j, a: w, b: W[(j, i)] });
            }
        }
        let sum: f64 = W.row(i).iter().sum();
        if (sum - 1.0).abs() > TOL {
            return Err(NetworkError::WeightNotStochastic { i, sum });
        }
    }
    Ok(())
}

/// The stamp of the neighbour's estimate that step `k` uses over a link of delay `tau`:
/// `k - 1 - tau` (docs/design.md §3); a stamp `<= 0` stands for `xhat_0`.
pub fn due_stamp(k: u64, tau: usize) -> i64 {
    k as i64 - 1 - tau as i64
}

/// Fixed per-link delays: `tau[i][j]` is the delay in steps of the directed link `j -> i`
/// (what `i` receives from `j`), 0 off the links and on the diagonal.
#[derive(Debug, Clone, PartialEq)]
pub struct Delays {
    tau: Vec<Vec<usize>>,
    taubar: usize,
}

impl Delays {
    /// Validates a delay matrix against the graph and the bound `taubar`. Signed input so that
    /// negative delays are reported, not wrapped.
    pub fn new(g: &Graph, tau: &[Vec<i64>], taubar: usize) -> Result<Self, NetworkError> {
        let n = g.n();
        if tau.len() != n || tau.iter().any(|r| r.len() != n) {
            let cols = tau.iter().map(|r| r.len()).find(|&c| c != n).unwrap_or(n);
            return Err(NetworkError::DelayShape { n, rows: tau.len(), cols });
        }
        let mut out = vec![vec![0usize; n]; n];
        for i in 0..n {
            for j in 0..n {
                let t = tau[i][j];
                if t < 0 {
                    return Err(NetworkError::DelayNegative { i, j, tau: t });
                }
                if t > 0 && !g.has_edge(i, j) {
                    return Err(NetworkError::DelayOnNonLink { i, j });
                }
                if t as u64 > taubar as u64 {
                    return Err(NetworkError::DelayAboveBound { i, j, tau: t, taubar });
                }
                out[i][j] = t as usize;
            }
        }
        Ok(Delays { tau: out, taubar })
    }

    /// Every link at the same delay `d` (`d <= taubar`).
    pub fn constant(g: &Graph, d: usize, taubar: usize) -> Result<Self, NetworkError> {
        let n = g.n();
        let mut m = vec![vec![0i64; n]; n];
        for &[i, j] in g.edges() {
            m[i][j] = d as i64;
            m[j][i] = d as i64;
        }
        Delays::new(g, &m, taubar)
    }

    /// Delay of the link `j -> i`.
    pub fn tau(&self, i: usize, j: usize) -> usize {
        self.tau[i][j]
    }

    /// The global bound `taubar`.
    pub fn taubar(&self) -> usize {
        self.taubar
    }

    /// The largest delay actually present.
    pub fn max_delay(&self) -> usize {
        self.tau.iter().flatten().copied().max().unwrap_or(0)
    }

    /// The matrix `tau[i][j]`.
    pub fn matrix(&self) -> &[Vec<usize>] {
        &self.tau
    }

    /// `W_r` of the paper (section II-C): the weights of the links whose delay is `r`; the
    /// diagonal of `W` belongs to `W_0`.
    pub fn split_weights(&self, W: &DMatrix<f64>, r: usize) -> DMatrix<f64> {
        let n = W.nrows();
        DMatrix::from_fn(n, n, |i, j| {
            if i == j {
                if r == 0 {
                    W[(i, i)]
                } else {
                    0.0
                }
            } else if self.tau[i][j] == r {
                W[(i, j)]
            } else {
                0.0
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Metropolis weights are symmetric, row- and column-stochastic, and zero off the links,
    /// on graphs with unequal degrees.
    #[test]
    fn metropolis_is_symmetric_doubly_stochastic() {
        let graphs = [
            Graph::cycle(6).unwrap(),
            Graph::new(5, &[[0, 1], [0, 2], [0, 3], [0, 4], [3, 4]]).unwrap(),
            Graph::ring_lattice(9, 2).unwrap(),
            Graph::complete(4).unwrap(),
        ];
        for g in &graphs {
            let W = metropolis_weights(g);
            validate_weights(g, &W).unwrap();
            for j in 0..g.n() {
                let col: f64 = W.column(j).iter().sum();
                assert!((col - 1.0).abs() < 1e-12);
            }
            assert!(W.iter().all(|&w| w >= 0.0));
        }
    }

    /// The split W = sum_r W_r holds and each link's weight sits in exactly one W_r.
    #[test]
    fn split_weights_partition_w() {
        let g = Graph::cycle(4).unwrap();
        let W = metropolis_weights(&g);
        let tau = vec![vec![0, 2, 0, 1], vec![0, 0, 3, 0], vec![0, 1, 0, 0], vec![2, 0, 3, 0]];
        let d = Delays::new(&g, &tau, 3).unwrap();
        let mut sum = DMatrix::zeros(4, 4);
        for r in 0..=3 {
            sum += d.split_weights(&W, r);
        }
        assert!((sum - &W).abs().max() < 1e-15);
        assert_eq!(d.split_weights(&W, 2)[(0, 1)], W[(0, 1)]);
        assert_eq!(d.split_weights(&W, 0)[(0, 1)], 0.0);
    }

    #[test]
    fn graph_errors_are_named() {
        assert_eq!(Graph::new(1, &[]), Err(NetworkError::TooFewSensors(1)));
        assert_eq!(Graph::new(3, &[[0, 3]]), Err(NetworkError::MissingSensor(0, 3, 3)));
        assert_eq!(Graph::new(3, &[[1, 1]]), Err(NetworkError::SelfLoop(1)));
        assert_eq!(Graph::new(3, &[[0, 1], [1, 0], [1, 2]]), Err(NetworkError::DuplicateEdge(0, 1)));
        assert_eq!(Graph::new(4, &[[0, 1], [2, 3]]), Err(NetworkError::Disconnected(vec![2, 3])));
    }

    #[test]
    fn delay_errors_are_named() {
        let g = Graph::cycle(4).unwrap();
        let mut tau = vec![vec![0i64; 4]; 4];
        tau[0][1] = 5;
        assert!(matches!(Delays::new(&g, &tau, 4), Err(NetworkError::DelayAboveBound { .. })));
        tau[0][1] = -1;
        assert!(matches!(Delays::new(&g, &tau, 4), Err(NetworkError::DelayNegative { .. })));
        tau[0][1] = 0;
        tau[0][2] = 1;
        assert!(matches!(Delays::new(&g, &tau, 4), Err(NetworkError::DelayOnNonLink { i: 0, j: 2 })));
    }

    #[test]
    fn weight_errors_are_named() {
        let g = Graph::cycle(4).unwrap();
        let mut W = metropolis_weights(&g);
        W[(0, 1)] += 0.1;
        assert!(matches!(validate_weights(&g, &W), Err(NetworkError::WeightNotSymmetric { .. })));
        let mut W = metropolis_weights(&g);
        W[(0, 2)] = 0.1;
        W[(2, 0)] = 0.1;
        assert!(matches!(validate_weights(&g, &W), Err(NetworkError::WeightOnNonEdge { .. })));
        let mut W = metropolis_weights(&g);
        W[(0, 0)] += 0.2;
        assert!(matches!(validate_weights(&g, &W), Err(NetworkError::WeightNotStochastic { .. })));
        let mut W = metropolis_weights(&g);
        W[(0, 1)] = -0.1;
        W[(1, 0)] = -0.1;
        W[(0, 0)] += 2.0 * 0.1 + 1.0 / 3.0;
        W[(1, 1)] += 2.0 * 0.1 + 1.0 / 3.0;
        assert!(matches!(validate_weights(&g, &W), Err(NetworkError::WeightNegative { .. })));
    }
}
