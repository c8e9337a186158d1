"""The one result type every solver returns (after scipy.optimize.OptimizeResult)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np


@dataclass
class RelaxResult:
    """Outcome of one relaxation.

    x         : (n, d) positions (held DOFs at their held values)
    fmax      : largest per-node force norm over the free DOFs (ASE's fmax)
    energy    : total energy at x
    nit       : iterations (Newton steps, FIRE steps, L-BFGS iterations, 1 for linear)
    nfev      : energy/gradient evaluations
    nhev      : Hessian assemblies
    wall_s    : wall time of the solve alone
    success   : fmax <= ftol reached (and no non-finite value met)
    message   : human-readable reason, from MESSAGES where possible
    method    : the method that ran ("linear", "newton", "fire", "lbfgs")
    ftol      : the requested fmax
    is_minimum: reduced true Hessian positive definite at x (None if not checked)
    min_eigenvalue : smallest eigenvalue of the reduced true Hessian, when computed
    slack_edges : indices of tension-only edges that are slack at x
    chosen_by : why this method ran (set by `auto`)
    certify_s : wall time of the minimum check (not included in wall_s)
    preconditioner : (Newton) the last preconditioner of the solve, which a later Newton
                solve may borrow (``relax(..., precondition=result)``); not in ``summary``
    """

    x: np.ndarray
    fmax: float
    energy: float
    nit: int
    nfev: int
    nhev: int
    wall_s: float
    success: bool
    message: str
    method: str
    ftol: float
    is_minimum: Optional[bool] = None
    min_eigenvalue: Optional[float] = None
    slack_edges: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    chosen_by: str = ""
    certify_s: float = 0.0
    preconditioner: Optional[object] = field(default=None, repr=False, compare=False)

    def summary(self) -> dict:
        """JSON-ready scalars (no arrays)."""
        return {
            "solver": self.method, "success": bool(self.success), "fmax": float(self.fmax),
            "energy": float(self.energy), "nit": int(self.nit), "nfev": int(self.nfev),
            "nhev": int(self.nhev), "wall_s": float(self.wall_s), "message": self.message,
            "ftol": float(self.ftol),
            "is_minimum": None if self.is_minimum is None else bool(self.is_minimum),
            "min_eigenvalue": None if self.min_eigenvalue is None else float(self.min_eigenvalue),
            "slack_edges": [int(e) for e in self.slack_edges], "chosen_by": self.chosen_by,
            "certify_s": float(self.certify_s),
        }


MESSAGES = {
    "converged": "converged: fmax <= ftol",
    "maxiter": "not converged: iteration limit reached",
    "nonfinite": "failed: non-finite energy or force",
    "linesearch": "not converged: line search found no decrease",
    "stalled": "not converged: no progress possible at machine precision",
    "floppy": "failed: network is floppy (zero modes on free DOFs)",
    "diverged": "failed: energy grew without bound (time step too large?)",
    "unbounded": "failed: energy unbounded below (a node ran away: no minimum holds it)",
    "saddle": "converged to a saddle point, not a minimum (reduced Hessian has a negative eigenvalue)",
    "orientation": "failed: 1-D edge orientations kept changing (energy not quadratic here)",
}
