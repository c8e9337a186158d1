"""ASE's FIRE on a clnet network, for comparison (ase is a benchmark-only dependency)."""
from __future__ import annotations

import time

import numpy as np

from physics_server.energy import Energy
from physics_server.network import Network


def ase_fire(net: Network, fmax: float, steps: int = 1_000_000, **fire_kwargs) -> dict:
    """Relax ``net`` (frame nodes held) with ase.optimize.FIRE; returns steps, time, energy."""
    from ase import Atoms
    from ase.calculators.calculator import Calculator, all_changes
    from ase.constraints import FixAtoms
    from ase.optimize import FIRE

    energy = Energy(net)
    n, d = net.positions.shape

    class Spring(Calculator):
        implemented_properties = ["energy", "forces"]

        def calculate(self, atoms=None, properties=("energy",), system_changes=all_changes):
            super().calculate(atoms, properties, system_changes)
            e, g = energy.value_and_gradient(self.atoms.positions[:, :d])
            forces = np.zeros((n, 3))
            forces[:, :d] = -g
            self.results = {"energy": e, "forces": forces}

    pos = np.zeros((n, 3))
    pos[:, :d] = net.positions
    atoms = Atoms(f"H{n}", positions=pos)
    atoms.set_constraint(FixAtoms(indices=np.flatnonzero(net.fixed.all(axis=1))))
    atoms.calc = Spring()
    opt = FIRE(atoms, logfile=None, **fire_kwargs)
    t0 = time.perf_counter()
    converged = opt.run(fmax=fmax, steps=steps)
    wall = time.perf_counter() - t0
    return {"steps": opt.nsteps, "wall_s": wall, "converged": bool(converged),
            "energy": float(atoms.get_potential_energy()), "x": atoms.positions[:, :d].copy()}
