"""FIRE 2.0 (Guenole et al. 2020). Placeholder until the vectorised version lands."""
from __future__ import annotations

from ..errors import SolverError

OPTIONS: dict = {}


def solve(problem, ftol, maxiter, certify, **options):
    raise SolverError("fire: not implemented yet")
