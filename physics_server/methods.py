"""The names of the relaxation methods: the one registry (stdlib only, so that a command-line
parser can check ``--solver`` before numpy and scipy are imported)."""
from __future__ import annotations

METHODS = ("linear", "newton", "fire", "lbfgs")  # each is a module of physics_server.solvers
AUTO = "auto"  # picks one of METHODS per scene and says why (RelaxResult.chosen_by)
CHOICES = (AUTO,) + METHODS
