"""jax-md's jitted float64 FIRE on a clnet network (benchmark-only; jax-md is not a dependency).

The loop runs inside jax.lax.while_loop and stops at ASE's test (largest per-node force
norm <= fmax) or at ``max_steps``. Compile time is measured apart from the run.
"""
from __future__ import annotations

import time

import numpy as np

from physics_server.network import Network


def available() -> bool:
    try:
        import jax  # noqa: F401
        import jax_md  # noqa: F401
    except ImportError:
        return False
    return True


def make_runner(net: Network, dt_start: float = 0.1, dt_max: float = 0.4):
    """A function ``run(fmax, max_steps) -> dict`` for linear-spring ``net`` (frame held)."""
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from jax_md import minimize, space

    if not net.is_linear:
        raise ValueError("jax-md peer: linear springs only")
    i, j = jnp.asarray(net.edges[:, 0]), jnp.asarray(net.edges[:, 1])
    k, rest = jnp.asarray(net.k), jnp.asarray(net.rest_length)
    free = jnp.asarray(~net.fixed, dtype=jnp.float64)

    def energy(R):
        s = jnp.linalg.norm(R[j] - R[i], axis=1)
        return 0.5 * jnp.sum(k * (s - rest) ** 2)

    grad = jax.grad(energy)

    def force(R, **kwargs):
        return -grad(R) * free

    _, shift = space.free()
    init, apply = minimize.fire_descent(force, shift, dt_start=dt_start, dt_max=dt_max)

    def fmax(state):
        return jnp.sqrt(jnp.max(jnp.sum(state.force ** 2, axis=1)))

    @jax.jit
    def loop(R, tol, max_steps):
        def cond(c):
            return (fmax(c[0]) > tol) & (c[1] < max_steps)

        def body(c):
            return apply(c[0]), c[1] + 1
        state, steps = jax.lax.while_loop(cond, body, (init(R), 0))
        return state.position, steps, fmax(state), energy(state.position)

    R0 = jnp.asarray(net.positions)
    t0 = time.perf_counter()
    jax.block_until_ready(loop(R0, 1.0, 1))
    compile_s = time.perf_counter() - t0

    def run(tol: float, max_steps: int = 200_000) -> dict:
        t0 = time.perf_counter()
        x, steps, fm, e = jax.block_until_ready(loop(R0, tol, max_steps))
        wall = time.perf_counter() - t0
        return {"steps": int(steps), "wall_s": wall, "converged": bool(fm <= tol), "fmax": float(fm),
                "energy": float(e), "x": np.asarray(x), "compile_s": compile_s}
    return run
