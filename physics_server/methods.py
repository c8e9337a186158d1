"""The names of the relaxation methods and which one ``auto`` takes for a network's size: the
one registry (stdlib only, so that a command-line parser can check ``--solver`` before numpy
and scipy are imported, and the solvers package imports a method's module only when used).

``auto`` (physics_server.solvers.default_method): "linear" for a 1-D all-linear network;
"dense" up to DENSE_AUTO_DOF DOFs without torsion springs (a tiny scene such as
symmetry-sim, 12 DOFs, then needs no scipy: its import was 0.3-0.5 s of the physics
server's CPU at start, BENCHMARKS.md "Issue 25: start-up, session 2"); "newton" otherwise.
"""
from __future__ import annotations

METHODS = ("linear", "newton", "dense", "fire", "lbfgs")  # each is a module of physics_server.solvers
AUTO = "auto"  # picks one of METHODS per scene and says why (RelaxResult.chosen_by)
CHOICES = (AUTO,) + METHODS
DENSE_AUTO_DOF = 64     # auto's dense path up to this many DOFs (free or held)
DENSE_MAX_DOF = 4000    # "dense" refuses more free DOFs (its matrix: 128 MB there)
