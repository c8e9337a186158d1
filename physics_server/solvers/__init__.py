"""One front door for relaxation: ``relax(net, hold, method=...)`` -> RelaxResult.

Methods: "linear" (exact, 1-D linear springs), "newton" (default in 2-D/3-D), "dense"
(Newton on the dense Hessian, numpy only: small networks), "fire" (FIRE 2.0, the paper's
method), "lbfgs" (L-BFGS, a strong-Wolfe search on the cancellation-free energy change);
"auto" picks (physics_server/methods.py) and says why in ``result.chosen_by``. A method's
module is imported when first used: the sparse ones import scipy, "dense" does not. Convergence is always judged by fmax, the largest per-node force norm
over the free DOFs (ASE's test), against ``ftol``.

Options common to every method:
  certify : "auto" (default), True/"full", "inertia" or False. Checks whether the end point
            is a minimum from the reduced true Hessian (``is_minimum``, ``min_eigenvalue``):
            "full" gives the smallest eigenvalue too; "inertia" only the LDL^T signs (one
            sparse factorisation); "auto" is "full" up to 20,000 free DOFs, else "inertia".
            A zero mode (floppy network) makes the result fail with the floppy message.
            Its time is reported in ``certify_s``, apart from ``wall_s``.
Method options are listed in each module's OPTIONS; an unknown option raises SolverError.
"""
from __future__ import annotations

import importlib
import numbers

import numpy as np

from ..energy import Energy
from .. import methods as _names
from ..errors import SolverError
from ..network import Hold, Network
from .problem import make_problem
from .result import MESSAGES, RelaxResult

__all__ = ["relax", "RelaxResult", "METHODS", "MESSAGES", "default_method", "method_for"]

METHODS = _names.METHODS
_COMMON = {"certify": "auto"}


def relax(net: Network, hold: Hold | None = None, x0=None, method: str = "auto",
          ftol: float = 1e-8, maxiter: int | None = None, energy: Energy | None = None,
          precondition: RelaxResult | None = None, **options) -> RelaxResult:
    """Relax the free DOFs of ``net`` (held: ``hold`` plus the frame ``net.fixed``).

    x0 : (n, d) start positions (default ``net.positions``); held DOFs are overwritten.
    ftol : target fmax; maxiter : iteration limit (None: the method's default).
    energy : a cached ``Energy`` for this topology (its Hessian pattern is reused).
    precondition : an earlier RelaxResult (Newton's) whose last factorisation Newton may
        start from instead of factoring anew: one over a superset of these free DOFs,
        e.g. the free state's for the clamped state (solvers/newton.py). It changes the
        path, not the answer (the same fmax test); other methods ignore it. A pure
        function of its arguments still: the borrowed factorisation is the earlier
        result's own, factored again from its kept matrix if its Factor has moved on.
    """
    if method == "auto":
        method, chosen_by = default_method(net)
    elif method in METHODS:
        chosen_by = "requested"
    else:
        raise SolverError(f"method: unknown method {method!r}; choose from {('auto',) + METHODS}")
    module = importlib.import_module(f"{__name__}.{method}")
    known = {**_COMMON, **module.OPTIONS}
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise SolverError(f"{method}: unknown option(s) {unknown}; known: {sorted(known)}")
    _check_limits(ftol, maxiter)
    problem = make_problem(net, Hold.frame(net) if hold is None else hold, x0, energy)
    extra = {"precondition": precondition} if method == "newton" and precondition is not None else {}
    result = module.solve(problem, ftol=float(ftol), maxiter=maxiter, **{**known, **options}, **extra)
    result.chosen_by = chosen_by
    return result


def method_for(net: Network, solver: str = "auto") -> tuple[str, str]:
    """The method ``relax(net, method=solver)`` runs and why (what a run's record and
    `clnet scene show` name)."""
    return default_method(net) if solver == "auto" else (solver, "requested")


def default_method(net: Network) -> tuple[str, str]:
    """The cheapest correct method for ``net`` and the reason."""
    from .linear import nonquadratic_reason   # (numpy only: its solve imports scipy)
    reason = nonquadratic_reason(net)
    if reason is None:
        return "linear", "auto: 1-D linear springs, energy quadratic in positions: exact linear solve"
    if net.n_dof <= _names.DENSE_AUTO_DOF and not len(net.triplets):
        return "dense", (f"auto: {reason}; {net.n_dof} DOFs (at most {_names.DENSE_AUTO_DOF}): "
                         "dense Newton, no sparse matrices")
    return "newton", f"auto: {reason}: sparse Newton"


def _check_limits(ftol, maxiter) -> None:
    if not isinstance(ftol, numbers.Real) or not np.isfinite(ftol) or ftol <= 0:
        raise SolverError(f"ftol: expected a positive finite number, got {ftol!r}")
    if maxiter is not None and (not isinstance(maxiter, numbers.Integral) or maxiter < 0):
        raise SolverError(f"maxiter: expected a non-negative integer or None, got {maxiter!r}")
