"""Physics of elastic networks: model, energies, solvers, scenes, and the Zenoh physics server."""
