"""PARDISO factorisations of every free mask of one topology through one symbolic analysis.

A mask's reduced Hessian (``MaskPattern``, hessian_pattern.py) is a principal part of the
topology's host pattern. It is factored as the host-sized matrix with the mask's values in
their host places and each DOF outside the mask as an identity row and column: that matrix
is block diagonal (the reduced one and an identity), so its Cholesky solve of (b, 0) is the
reduced solve of b, and every mask (a task's free and clamped states, each hold) has the
same pattern, so one ordering and one symbolic analysis serve them all. Each mask keeps its
own numeric factorisation (a slot of the analysis), so the free state's stays for the next
step while the clamped state factors its own. The ordering is the host's, a function of the
topology only, so a restarted process factors every mask to the same bits whatever it met
first. Measured at 1e5 edges (the `random` scene, 67k DOF): one analysis 0.2-0.3 s CPU
instead of one per mask (BENCHMARKS.md, "The cold step at 1e5").
"""
from __future__ import annotations

import weakref

import numpy as np

from . import pardiso


class Embedded:
    """One mask's factorisation in the host's analysis (the ``pardiso.Cholesky`` interface
    over the reduced matrix): ``factor`` takes the reduced CSR data, ``solve`` a reduced
    right-hand side."""

    def __init__(self, cholesky: "pardiso.Cholesky", upper: np.ndarray, where: np.ndarray,
                 identity: np.ndarray, dofs: np.ndarray, n_upper: int):
        self._cholesky = cholesky
        self._upper, self._where, self._identity = upper, where, identity   # (see embedded())
        self._dofs, self._n_upper = dofs, n_upper

    def factor(self, data: np.ndarray) -> None:
        values = np.zeros(self._n_upper, dtype=self._cholesky.dtype)
        values[self._where] = data[self._upper]
        values[self._identity] = 1.0
        self._cholesky.factor(values)

    def solve(self, b: np.ndarray) -> np.ndarray:
        full = np.zeros(self._cholesky.analysis.n, dtype=self._cholesky.dtype)
        full[self._dofs] = b
        return self._cholesky.solve(full)[self._dofs]


class _Hosted:
    """A host's upper triangle (its positions over the host's data, the index of each
    host entry among them, each row's diagonal) and its analyses, each of up to
    pardiso.MAX_FACTORS factorisations: another analysis of the same pattern (the same
    ordering, the same bits) when all are taken."""

    def __init__(self, host, single: bool):
        upper = pardiso.upper_csr(host)
        self.ok = upper is not None
        if not self.ok:
            return
        keep, self.indices, self.indptr = upper
        self.keep = keep
        self.index = np.cumsum(keep) - 1
        self.size, self.single = host.size, single
        self.analyses: list[pardiso.Analysis] = []

    def cholesky(self) -> "pardiso.Cholesky":
        for analysis in self.analyses:
            chol = analysis.cholesky()
            if chol is not None:
                return chol
        analysis = pardiso.Analysis(self.indptr, self.indices, self.size, self.single, pardiso.MAX_FACTORS)
        self.analyses.append(analysis)
        return analysis.cholesky()


_HOSTS: dict[tuple[int, bool], tuple[weakref.ref, _Hosted]] = {}


def embedded(pattern, single: bool) -> Embedded | None:
    """A factorisation of ``pattern``'s matrices (a MaskPattern) in its host's analysis;
    None when the host's pattern is not one PARDISO takes (then the caller analyses the
    mask's own)."""
    host = pattern.host
    key = (id(host), single)
    entry = _HOSTS.get(key)
    if entry is None or entry[0]() is not host:
        entry = (weakref.ref(host), _Hosted(host, single))
        _HOSTS[key] = entry
        weakref.finalize(host, _HOSTS.pop, key, None)
    hosted = entry[1]
    if not hosted.ok:
        return None
    slots = pattern.host_slots()
    upper = hosted.keep[slots]           # the reduced entries in the upper triangle (the map keeps order)
    outside = np.ones(host.size, dtype=bool)
    outside[pattern.dofs] = False
    return Embedded(hosted.cholesky(), upper, hosted.index[slots[upper]],
                    hosted.indptr[:-1][outside], pattern.dofs, len(hosted.indices))
