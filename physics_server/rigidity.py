"""Floppy and disconnected networks, named before a solver meets them.

A network that cannot hold still under a hold (which DOFs are held) makes every solver fail
in a way that says nothing about the cause ("fmax 6.66e-16 > ftol 1e-13", an error of nan
after 0 steps). ``check(net, hold)`` finds the cause and raises ``NetworkError`` with the
nodes to look at:

1. **Parts held by nothing** (graph, exact, O(E)): connected components of the edge graph
   with no held DOF among their nodes (they can translate freely), and nodes with free DOFs
   but no edge at all. Torsion springs do not count as connections: an angle spring fixes
   no length, so a node reached only through one can still slide.
2. **Floppy modes** (linear algebra, at a state x): displacements of the free DOFs that cost
   no energy to second order. First the *linearised* stiffness, every edge counted as a
   taut spring (K = sum_e k_e u_e u_e^T over the free DOFs, plus the torsion springs'
   k_theta grad(theta) grad(theta)^T): its null space is the set of first-order mechanisms
   (the Maxwell-Calladine count: dim null = d n_free - rank of the compatibility matrix).
   A tension-only edge counts as taut here although it may be slack at x: before a solve the
   state is not known, and the relaxation may well pull it taut, so the check names only
   mechanisms that no tightening can remove. Then the verdict: a mechanism of K is floppy
   only if the **true Hessian at x** has no curvature along it either. On the null space N
   of K, the true Hessian reduces to its stress (geometric) part N^T G N, with
   G = sum_e (f_e / s_e)(I - u_e u_e^T) + the torsion springs' (theta - theta0) term (slack
   edges carry f = 0, so they add nothing). A network under tension is rigid to second order
   (prestress-stable) along every direction where N^T G N is positive: a string of collinear
   taut edges holds its middle node, although its linear part is floppy. Directions where
   N^T G N <= tol are the floppy modes; the nodes with the largest components of those null
   vectors are named.

   The state: before a solve (``clnet relax``, ``Physics.__init__``) the only state known
   is the start, the hold applied to the reference positions, with the run's L; its stress
   is the stress the verdict uses. A mechanism held only by tension that the relaxation
   has yet to build is therefore reported (and one held by tension the relaxation will
   release is not). Handed a relaxed x (e.g. after a failed solve), the verdict is that of
   the equilibrium.

   How: at most DENSE_MAX free DOFs, a dense Cholesky of K - tol I decides "rigid" (the
   common case), else a dense eigendecomposition gives N. Larger: the inertia of a sparse
   LDL^T of K - tol I (qdldl, Sylvester's law: all pivots positive means rigid), else one
   sparse LU of K + |sigma| I and shift-invert Lanczos for the MAX_MODES eigenvalues
   nearest zero (a lower bound on the count then). A check that cannot finish never
   blocks: it reports nothing.

One special case is closed-form and checked on the graph: a free node with exactly one edge,
no torsion spring and no load swings about its neighbour (in equilibrium its single edge
carries no force, so no prestress holds it), whatever the tension at the state the check
is handed. It is reported as a floppy mode.

Cost, against one cold relaxation of the same free hold (Newton, the scene's ftol; 2 shared
cores, minimum of repeats, so ranges): nonlinear-39 (50 free DOFs) graph checks 0.05 ms,
full check 0.22-0.27 ms against 3.3-12 ms (2-8 %); random 1e3 edges (664 free DOFs) graph
0.14 ms, full 2.6 ms against 18 ms (14 %); random 1e4 (6662) graph 0.6 ms (0.1-0.6 %), full
22-110 ms against 99-590 ms (about 20 %: one sparse LDL^T, the size of a Newton iteration).
So ``modes="auto"`` runs the mode check only up to DENSE_MAX free DOFs and the graph checks
always: that is what ``Physics.__init__`` does for every task's free hold. ``clnet relax``
runs the full check (a one-off).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from .energy import _TINY, _angle_parts, _phi_hessian, edge_state
from .errors import NetworkError
from .network import Hold, Network

DENSE_MAX = 600      # free DOFs up to which K is factorised densely
MAX_MODES = 6        # eigenvalues nearest zero asked of Lanczos for a large network
ZERO_TOL = 1e-9      # relative to the largest diagonal entry of K: a zero eigenvalue
NAME_FRACTION = 0.3  # a node is named when its share of a floppy mode is this much of the largest
MAX_NAMED = 8        # nodes named in one message


@dataclass(frozen=True)
class FloppyModes:
    """Floppy modes of the free DOFs at one state.

    count       : number of floppy directions found (a lower bound when ``exhausted`` is False)
    nodes       : nodes that move in them, largest share first
    directions  : (len(nodes), d) unit displacement of each named node in the leading mode
    vectors     : (count, n, d) the modes as node displacements (unit norm each)
    first_order : dimension found of the null space of the linearised stiffness (before the
                  stress term's verdict)
    exhausted   : True when every zero eigenvalue was found (dense), False when Lanczos
                  found MAX_MODES and there may be more
    method      : how it was decided: "cholesky" or "ldl" (rigid, fast path), "dense" or
                  "lanczos" (eigenvectors), "undecided" (could not finish: nothing reported)
    """

    count: int
    nodes: tuple[int, ...]
    directions: np.ndarray
    vectors: np.ndarray
    first_order: int
    exhausted: bool
    method: str
    stabilised: int = 0   # first-order mechanisms the prestress holds (rigid to second order)


@dataclass(frozen=True)
class Report:
    """What ``diagnose`` found; ``problems`` are one-line messages (empty: rigid)."""

    unheld_parts: list = field(default_factory=list)   # arrays of nodes held by nothing
    edgeless: list = field(default_factory=list)       # nodes with free DOFs and no edge
    dangling: list = field(default_factory=list)       # free nodes with one edge only (d >= 2)
    modes: Optional[FloppyModes] = None
    problems: list = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


# --- the graph -----------------------------------------------------------------------------

def _nodes_text(nodes, limit: int = MAX_NAMED) -> str:
    nodes = [int(v) for v in nodes]
    head = ", ".join(str(v) for v in nodes[:limit])
    more = f" and {len(nodes) - limit} more" if len(nodes) > limit else ""
    return f"node{'s' if len(nodes) > 1 else ''} {head}{more}"


SMALL_GRAPH = 1000   # nodes up to which components are found by label propagation (no scipy overhead)


def _components(n: int, edges: np.ndarray) -> np.ndarray:
    """(n,) component label of every node of the edge graph (labels 0..c-1)."""
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if n > SMALL_GRAPH or not len(edges):
        import scipy.sparse as sp  # (here: a small network's checks need no scipy)
        import scipy.sparse.csgraph as csgraph
        graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
        return csgraph.connected_components(graph, directed=False)[1]
    i, j = edges[:, 0], edges[:, 1]
    label = np.arange(n)
    while True:  # min-label propagation with pointer jumping
        m = np.minimum(label[i], label[j])
        new = label.copy()
        np.minimum.at(new, i, m)
        np.minimum.at(new, j, m)
        new = new[new]
        if np.array_equal(new, label):
            return np.unique(label, return_inverse=True)[1].ravel()
        label = new


def unheld_parts(net: Network, hold: Hold) -> tuple[list[np.ndarray], list[int]]:
    """(parts, edgeless): connected components of the edge graph (two nodes or more) with no
    held DOF, and nodes with a free DOF but no edge. Exact; O(n + E)."""
    n = net.n_nodes
    e = net.edges
    label = _components(n, e)
    held = np.asarray(hold.mask).any(axis=1)
    held_labels = np.zeros(label.max() + 1 if n else 0, dtype=bool)
    held_labels[label[held]] = True
    degree = np.bincount(e.ravel(), minlength=n)
    has_free = ~np.asarray(hold.mask).all(axis=1)
    edgeless = [int(v) for v in np.flatnonzero((degree == 0) & has_free)]
    parts = []
    for lab in np.flatnonzero(~held_labels):
        nodes = np.flatnonzero(label == lab)
        if len(nodes) > 1:
            parts.append(nodes)
    return parts, edgeless


def dangling_nodes(net: Network, hold: Hold) -> list[int]:
    """Nodes (d >= 2, no DOF held, no torsion spring, no load) with exactly one edge."""
    if net.dim < 2:
        return []
    n = net.n_nodes
    degree = np.bincount(net.edges.ravel(), minlength=n)
    free_node = ~np.asarray(hold.mask).any(axis=1)
    in_torsion = np.zeros(n, dtype=bool)
    if len(net.triplets):
        in_torsion[net.triplets.ravel()] = True
    loaded = np.zeros(n, dtype=bool) if net.load is None else np.any(net.load != 0, axis=1)
    return [int(v) for v in np.flatnonzero((degree == 1) & free_node & ~in_torsion & ~loaded)]


# --- the stiffness -------------------------------------------------------------------------

def _assemble(net: Network, free: np.ndarray, blocks_edges: np.ndarray,
              blocks_torsion: Optional[np.ndarray], dense: bool):
    """Free-DOF block of a matrix from per-edge (E, 2d, 2d) and per-torsion (T, 6, 6)
    blocks: a dense array (small systems) or CSR."""
    d = net.dim
    size = int(free.sum())
    index = np.full(net.n_dof, -1, dtype=np.int64)
    index[free] = np.arange(size)
    rows, cols, vals = [], [], []
    for nodes, blocks in ((net.edges, blocks_edges), (net.triplets, blocks_torsion)):
        if blocks is None or not len(nodes):
            continue
        dofs = index[(nodes[:, :, None] * d + np.arange(d)[None, None, :]).reshape(len(nodes), -1)]
        m = dofs.shape[1]
        rows.append(np.repeat(dofs, m, axis=1).ravel())
        cols.append(np.tile(dofs, (1, m)).ravel())
        vals.append(blocks.ravel())
    if not dense:
        import scipy.sparse as sp
    if not rows:
        return np.zeros((size, size)) if dense else sp.csr_matrix((size, size))
    r, c, v = (np.concatenate(a) for a in (rows, cols, vals))
    keep = (r >= 0) & (c >= 0)
    r, c, v = r[keep], c[keep], v[keep]
    if dense:
        return np.bincount(r * size + c, v, minlength=size * size).reshape(size, size)
    return sp.coo_matrix((v, (r, c)), shape=(size, size)).tocsr()


def _pair_blocks(K: np.ndarray) -> np.ndarray:
    """(E, d, d) -> (E, 2d, 2d) [[K, -K], [-K, K]]."""
    E, d, _ = K.shape
    out = np.empty((E, 2, d, 2, d))
    out[:, 0, :, 0, :] = K
    out[:, 1, :, 1, :] = K
    out[:, 0, :, 1, :] = -K
    out[:, 1, :, 0, :] = -K
    return out.reshape(E, 2 * d, 2 * d)


_ARMS = np.kron(np.array([[1, -1, 0], [0, -1, 1]], dtype=float), np.eye(2))  # (4, 6)


def stiffness_parts(net: Network, x: np.ndarray, free: np.ndarray, dense: bool = False,
                    stress: bool = True):
    """(K, G) over the free DOFs at x: K the linearised stiffness with every edge taut
    (k_e, or its tangent k_e + 3 k3_e delta^2 where stretched) and the torsion springs'
    k_theta grad grad^T; G the stress (geometric) term of the true Hessian (None unless
    ``stress``). On edges taut at x, K + G is the true Hessian (``Energy.hessian``)."""
    d = net.dim
    free = np.asarray(free, dtype=bool)
    es = edge_state(net, x)
    tangent = np.maximum(net.k + 3.0 * net.k3 * es.delta**2, 0.0)
    nn = es.unit[:, :, None] * es.unit[:, None, :]
    K_t = G_t = None
    if len(net.triplets):
        a, b, a2, b2, dtheta, grad_a, grad_b = _angle_parts(net, x)
        grad = np.concatenate([grad_a, grad_b], axis=1) @ _ARMS          # (T, 6)
        K_t = net.k_theta[:, None, None] * grad[:, :, None] * grad[:, None, :]
        if stress:
            hess = np.zeros((len(a), 4, 4))
            hess[:, :2, :2] = -_phi_hessian(a, a2)
            hess[:, 2:, 2:] = _phi_hessian(b, b2)
            G_t = np.einsum("ai,tab,bj->tij", _ARMS, (net.k_theta * dtheta)[:, None, None] * hess, _ARMS)
    K = _assemble(net, free, _pair_blocks(tangent[:, None, None] * nn), K_t, dense)
    if not stress:
        return K, None
    t = es.force / np.maximum(es.s, _TINY)
    G = _assemble(net, free, _pair_blocks(t[:, None, None] * (np.eye(d)[None] - nn)), G_t, dense)
    return K, G


def _null_space(K, tol: float) -> tuple[Optional[np.ndarray], bool, str]:
    """(N, exhausted, method): orthonormal columns spanning the eigenvectors of K (dense
    array or CSR) with eigenvalue <= tol; N is None when that could not be decided."""
    n = K.shape[0]
    if isinstance(K, np.ndarray):
        try:  # fast path: K - tol I positive definite, so no eigenvalue <= tol
            np.linalg.cholesky(K - tol * np.eye(n))
            return np.zeros((n, 0)), True, "cholesky"
        except np.linalg.LinAlgError:
            pass
        w, V = np.linalg.eigh(K)
        return V[:, w <= tol], True, "dense"
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla
    shifted = (K - tol * sp.identity(n, format="csr")).tocsr()
    try:  # fast path: the inertia of LDL^T (Sylvester): all pivots of K - tol I positive
        from .solvers.factor import Factor
        pivots = Factor().factorize(shifted, pivots=True)
        if np.all(pivots > 0):
            return np.zeros((n, 0)), True, "ldl"
    except (ImportError, ArithmeticError):
        pass
    k = min(MAX_MODES, n - 2)
    sigma = -1e-3 * tol if tol > 0 else -1e-12
    try:
        lu = spla.splu((K - sigma * sp.identity(n, format="csr")).tocsc())
        op = spla.LinearOperator((n, n), matvec=lu.solve, dtype=float)
        w, V = spla.eigsh(K, k=k, sigma=sigma, which="LM", OPinv=op, tol=1e-10)
    except (RuntimeError, spla.ArpackNoConvergence):
        return None, False, "undecided"   # never block a run on a check that did not finish
    zero = w <= tol
    return V[:, zero], not bool(zero.all()), "lanczos"


def floppy_modes(net: Network, hold: Hold, x: Optional[np.ndarray] = None,
                 zero_tol: float = ZERO_TOL) -> FloppyModes:
    """Floppy modes of the free DOFs at ``x`` (default: the hold applied to the reference
    positions); see the module docstring for the linearised test and the stress verdict."""
    n, d = net.positions.shape
    x = hold.apply(net.positions if x is None else x)
    free = hold.free
    size = int(free.sum())
    dense = size <= DENSE_MAX
    if size == 0:
        return FloppyModes(0, (), np.zeros((0, d)), np.zeros((0, n, d)), 0, True, "none")
    K, _ = stiffness_parts(net, x, free, dense=dense, stress=False)
    diag = np.diag(K) if dense else K.diagonal()
    scale = max(float(np.max(np.abs(diag))), _TINY)
    tol = zero_tol * scale
    N, exhausted, method = _null_space(K, tol)
    if N is None or N.shape[1] == 0:
        return FloppyModes(0, (), np.zeros((0, d)), np.zeros((0, n, d)), 0, exhausted, method)
    first = N.shape[1]
    _, G = stiffness_parts(net, x, free, dense=dense, stress=True)
    S = N.T @ (G @ N)
    w, U = np.linalg.eigh(0.5 * (S + S.T))
    floppy = w <= tol
    modes = N @ U[:, floppy]                     # (size, m)
    m = modes.shape[1]
    vectors = np.zeros((m, n * d))
    vectors[:, free] = modes.T
    vectors = vectors.reshape(m, n, d)
    if m == 0:
        return FloppyModes(0, (), np.zeros((0, d)), vectors, first, exhausted, method, first)
    share = np.sqrt(np.sum(vectors**2, axis=(0, 2)))     # each node's part over all modes
    order = np.argsort(-share, kind="stable")
    named = [int(v) for v in order if share[v] >= NAME_FRACTION * share[order[0]]]
    lead = vectors[0]
    directions = np.array([lead[v] / max(np.linalg.norm(lead[v]), _TINY) for v in named])
    return FloppyModes(m, tuple(named), directions, vectors, first, exhausted, method, first - m)


# --- the verdict ---------------------------------------------------------------------------

def diagnose(net: Network, hold: Hold, x: Optional[np.ndarray] = None, modes="auto",
             zero_tol: float = ZERO_TOL) -> Report:
    """Everything that keeps the network under ``hold`` from having an isolated minimum.
    ``modes``: True runs the mode check, False the graph checks only (O(E)), "auto" the
    mode check only where it is cheap against a relaxation (at most DENSE_MAX free DOFs)."""
    if modes == "auto":
        modes = int(hold.free.sum()) <= DENSE_MAX
    parts, edgeless = unheld_parts(net, hold)
    dangling = dangling_nodes(net, hold)
    problems = []
    for nodes in parts:
        problems.append(f"{_nodes_text(nodes)} form a part held by nothing "
                        "(no frame or input node among them, and no edge to one)")
    if edgeless:
        many = len(edgeless) > 1
        problems.append(f"{_nodes_text(edgeless)} {'have' if many else 'has'} no edges "
                        f"(nothing holds {'them' if many else 'it'})")
    if dangling:
        problems.append(f"floppy mode: {_nodes_text(dangling)} {'hang' if len(dangling) > 1 else 'hangs'} "
                        "on a single edge and can swing freely (no stiffness across the edge)")
    found = None
    if modes and not problems:
        found = floppy_modes(net, hold, x, zero_tol)
        if found.count:
            axes = "xyz"[:net.dim]
            along = ", ".join(f"({', '.join(f'{c:.2f}' for c in u)}) at node {v}"
                              for v, u in list(zip(found.nodes, found.directions))[:3])
            count = f"{found.count}{'' if found.exhausted else ' or more'}"
            problems.append(f"floppy mode: {_nodes_text(found.nodes)} can move freely "
                            f"(no stiffness along {along}; {count} zero mode(s) of the free "
                            f"{'/'.join(axes)} DOFs, not held by the tension at this state either)")
    return Report(parts, edgeless, dangling, found, problems)


def check(net: Network, hold: Hold, x: Optional[np.ndarray] = None, modes=True,
          where: str = "") -> None:
    """Raise ``NetworkError`` (one line, the nodes named) if the network under ``hold`` has a
    part held by nothing or a floppy mode; ``where`` prefixes the message (e.g. the task).
    ``modes`` as in ``diagnose``."""
    report = diagnose(net, hold, x, modes)
    if not report.ok:
        raise NetworkError((f"{where}: " if where else "") + "; ".join(report.problems))
