"""Energy, gradient and Hessian against central finite differences; edge-law behaviour;
network validation. Independent truths: finite differences and eigenvalues."""
from __future__ import annotations

import numpy as np
import pytest

from physics_server.energy import Energy, edge_lengths
from physics_server.errors import NetworkError
from physics_server.network import Hold, make_network, signed_angles


def _random_net(d: int, seed: int, *, law: str = "linear", torsion: bool = False, load: bool = False,
                n: int = 7, stretch=(0.6, 1.3)):
    """Small random network: a chain plus random chords, rest lengths spread around s."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d)) * 2.0
    chain = np.stack([np.arange(n - 1), np.arange(1, n)], axis=1)
    extra = rng.integers(0, n, size=(2 * n, 2))
    extra = extra[extra[:, 0] != extra[:, 1]]
    edges = np.unique(np.sort(np.concatenate([chain, extra]), axis=1), axis=0)
    s = edge_lengths(x, edges)
    rest = s * rng.uniform(*stretch, size=len(edges))
    k = rng.uniform(0.5, 2.0, size=len(edges))
    k3 = rng.uniform(-0.3, 1.0, size=len(edges)) if law == "cubic" else 0.0
    trip, k_theta, theta0 = (), (), None
    if torsion:
        trip = np.array([[i, i + 1, i + 2] for i in range(n - 2)])
        k_theta = rng.uniform(0.5, 2.0, size=len(trip))
        theta0 = signed_angles(x, trip) + rng.uniform(-0.4, 0.4, size=len(trip))
    return make_network(x, edges, k=k, l=0.4 * rest, L=0.6 * rest, k3=k3,
                        tension_only=(law == "tension"), triplets=trip, k_theta=k_theta,
                        theta0=theta0, load=rng.normal(size=(n, d)) if load else None), x


def _fd_gradient(energy: Energy, x: np.ndarray, h: float) -> np.ndarray:
    g = np.zeros(x.size)
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        g[i] = (energy.value(x + e.reshape(x.shape)) - energy.value(x - e.reshape(x.shape))) / (2 * h)
    return g.reshape(x.shape)


def _fd_hessian(energy: Energy, x: np.ndarray, h: float) -> np.ndarray:
    H = np.zeros((x.size, x.size))
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        gp = energy.value_and_gradient(x + e.reshape(x.shape))[1]
        gm = energy.value_and_gradient(x - e.reshape(x.shape))[1]
        H[:, i] = ((gp - gm) / (2 * h)).ravel()
    return H


CASES = [(d, law, torsion, load) for d in (1, 2, 3) for law in ("linear", "tension", "cubic")
         for torsion in ((False, True) if d == 2 else (False,)) for load in (False, True)]


@pytest.mark.parametrize("d,law,torsion,load", CASES)
@pytest.mark.parametrize("seed", [0, 1])
def test_gradient_and_hessian_match_finite_differences(d, law, torsion, load, seed):
    net, x = _random_net(d, seed, law=law, torsion=torsion, load=load)
    energy = Energy(net)
    _, g = energy.value_and_gradient(x)
    np.testing.assert_allclose(g, _fd_gradient(energy, x, 1e-6), rtol=1e-6, atol=1e-7)
    H = energy.hessian(x).toarray()
    np.testing.assert_allclose(H, H.T, atol=1e-12)
    np.testing.assert_allclose(H, _fd_hessian(energy, x, 1e-6), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("side", [-1.0, 1.0])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_tension_only_near_slack_transition(side, d):
    """Rest lengths 1e-4 (relative) either side of s: finite differences of step 1e-7 stay
    on one side of the kink, so gradient and Hessian must match there."""
    net, x = _random_net(d, 3, law="tension")
    s = edge_lengths(x, net.edges)
    rest = s * (1.0 - side * 1e-4)
    net = make_network(x, net.edges, k=net.k, l=0.0, L=rest, tension_only=True)
    energy = Energy(net)
    slack = energy.edge_state(x).slack
    assert (not slack.any()) if side > 0 else slack.all()   # side > 0: just taut
    np.testing.assert_allclose(energy.value_and_gradient(x)[1], _fd_gradient(energy, x, 1e-7), atol=1e-8)
    np.testing.assert_allclose(energy.hessian(x).toarray(), _fd_hessian(energy, x, 1e-7), rtol=1e-5, atol=1e-6)


def test_slack_edge_carries_no_force():
    net, x = _random_net(2, 4, law="tension")
    energy = Energy(net)
    es = energy.edge_state(x)
    assert es.slack.any() and (~es.slack).any()
    assert np.all(es.force[es.slack] == 0.0)
    keep = ~es.slack
    taut = make_network(x, net.edges[keep], k=net.k[keep], l=net.l[keep], L=net.L[keep], tension_only=True)
    e_all, g_all = energy.value_and_gradient(x)
    e_taut, g_taut = Energy(taut).value_and_gradient(x)
    assert e_all == pytest.approx(e_taut, rel=1e-14)
    np.testing.assert_allclose(g_all, g_taut, atol=1e-14)


@pytest.mark.parametrize("d,torsion", [(2, False), (2, True), (3, False), (1, False)])
def test_projected_hessian_is_psd(d, torsion):
    net, x = _random_net(d, 5, law="cubic", torsion=torsion, stretch=(0.5, 1.6), n=9)
    energy = Energy(net)
    true = energy.hessian(x).toarray()
    projected = energy.hessian(x, project=True).toarray()
    scale = np.abs(true).max()
    assert np.linalg.eigvalsh(projected)[0] >= -1e-12 * scale
    if d > 1:   # compressed edges give negative transverse curvature: the true one is indefinite
        assert np.linalg.eigvalsh(true)[0] < -1e-8 * scale


@pytest.mark.parametrize("d", [2, 3])
def test_projected_equals_true_when_all_edges_in_tension(d):
    net, x = _random_net(d, 6, stretch=(0.5, 0.95))
    energy = Energy(net)
    assert np.all(energy.edge_state(x).force > 0)
    np.testing.assert_allclose(energy.hessian(x, project=True).toarray(), energy.hessian(x).toarray(), atol=1e-14)


@pytest.mark.parametrize("d,torsion", [(1, False), (2, True), (3, False)])
def test_reduced_hessian_is_sliced_full(d, torsion):
    net, x = _random_net(d, 7, law="cubic", torsion=torsion, n=8)
    energy = Energy(net)
    free = np.random.default_rng(0).random(x.size) < 0.6
    full = energy.hessian(x).toarray()
    np.testing.assert_allclose(energy.hessian(x, free).toarray(), full[np.ix_(free, free)], atol=1e-14)
    # a second call reuses the cached pattern and must agree at another configuration
    x2 = x + 0.05
    np.testing.assert_allclose(energy.hessian(x2, free).toarray(),
                               energy.hessian(x2).toarray()[np.ix_(free, free)], atol=1e-14)


def _doubled_net(d: int, torsion: bool):
    """A random network with one edge given twice (parallel springs) and a node no element
    touches (the last)."""
    net, x = _random_net(d, 3, law="cubic", torsion=torsion, n=9)
    edges = np.concatenate([net.edges, net.edges[:1]])
    pick = np.concatenate([np.arange(len(net.edges)), [0]])
    x = np.concatenate([x, x[:1] + 1.0])
    return make_network(x, edges, k=net.k[pick], l=net.l[pick], L=net.L[pick], k3=net.k3[pick],
                        triplets=net.triplets, k_theta=net.k_theta, theta0=net.theta0), x


@pytest.mark.parametrize("d,torsion", [(1, False), (2, False), (2, True), (3, False)])
def test_the_host_pattern_laid_out_by_arithmetic_is_the_sorted_coo_one(d, torsion):
    """The topology's host pattern (every DOF, every node's diagonal block) equals the CSR
    that scipy sorts out of the elements' DOF pairs plus the diagonal, and a mask's pattern
    leaves out the untouched node's DOFs: its Hessian is the full one's free part, with
    the parallel springs summed (checked against finite differences)."""
    import scipy.sparse as sp
    net, x = _doubled_net(d, torsion)
    energy = Energy(net)
    host = energy.hessian_pattern().host
    n = net.n_nodes
    groups = [net.edges] + ([net.triplets] if torsion else [])
    groups.append(np.arange(n)[:, None])   # every node's own block
    dofs = [(g[:, :, None] * d + np.arange(d)).reshape(len(g), -1) for g in groups]
    rows = np.concatenate([np.repeat(f, f.shape[1], axis=1).ravel() for f in dofs])
    cols = np.concatenate([np.tile(f, (1, f.shape[1])).ravel() for f in dofs])
    coo = sp.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n * d, n * d)).tocsr()
    coo.sort_indices()
    assert np.array_equal(host.indptr, coo.indptr) and np.array_equal(host.indices, coo.indices)
    H = energy.hessian(x).toarray()
    np.testing.assert_allclose(H, _fd_hessian(energy, x, 1e-6), rtol=1e-5, atol=1e-6)
    free = np.random.default_rng(0).random(x.size) < 0.7
    free[-d:] = True
    reduced = energy.hessian(x, free)
    np.testing.assert_array_equal(reduced.toarray(), H[np.ix_(free, free)])
    lonely = np.flatnonzero(free)[-d:]   # the untouched node's rows hold nothing, not even zeros
    assert np.all(np.diff(reduced.indptr)[-d:] == 0) and not np.isin(lonely, free.nonzero()[0][reduced.indices]).any()


def test_every_mask_of_a_topology_shares_one_host_pattern_and_keeps_its_own():
    net, x = _random_net(2, 4, n=8)
    energy = Energy(net)
    a, b = np.ones(x.size, dtype=bool), np.ones(x.size, dtype=bool)
    a[:2], b[:5] = False, False
    pa = energy.hessian_pattern(a)
    other = energy.with_network(net.with_L(net.L * 1.1))
    assert other.hessian_pattern(a) is pa and other.hessian_pattern(b).host is pa.host
    assert energy.hessian_pattern(b) is not pa and energy.hessian_pattern(b.copy()) is energy.hessian_pattern(b)


@pytest.mark.parametrize("kwargs,field", [
    (dict(positions=[[0.0, np.nan], [1.0, 0.0]]), "positions"),
    (dict(edges=[[0, 5]]), "edges"),
    (dict(edges=[[1, 1]]), "edges"),
    (dict(k=[1.0, 2.0]), "k"),
    (dict(k=-1.0), "k"),
    (dict(L=np.inf), "L"),
    (dict(fixed=np.zeros((3, 2), bool)), "fixed"),
    (dict(load=np.zeros((2, 3))), "load"),
    (dict(L_min=2.0, L_max=1.0), "L_min"),
    (dict(l=-1.0, L=2.0), "natural rest length must be >= 0"),
    (dict(l=0.5, L=-1.0, L_min=-2.0), "rest length must be >= 0"),
])
def test_network_validation_names_the_field(kwargs, field):
    base = dict(positions=[[0.0, 0.0], [1.0, 0.0]], edges=[[0, 1]])
    base.update(kwargs)
    positions, edges = base.pop("positions"), base.pop("edges")
    with pytest.raises(NetworkError, match=field):
        make_network(positions, edges, **base)


def test_hold_validation_names_the_field():
    with pytest.raises(NetworkError, match="Hold.values"):
        Hold(np.zeros((2, 2), bool), np.zeros((3, 2)))
    with pytest.raises(NetworkError, match="Hold.values"):
        Hold(np.ones((1, 1), bool), np.array([[np.nan]]))
