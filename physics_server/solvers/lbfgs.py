"""L-BFGS-B through scipy. Placeholder until the vectorised version lands."""
from __future__ import annotations

from ..errors import SolverError

OPTIONS: dict = {}


def solve(problem, ftol, maxiter, certify, **options):
    raise SolverError("lbfgs: not implemented yet")
