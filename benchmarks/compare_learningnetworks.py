"""Run the stiffness (k) rule of LearningNetworks (the paper's first author's research code)
on a clnet scene, and check its states and learned stiffnesses with clnet's physics.

Benchmark-only: LearningNetworks is not part of clnet, not a dependency, and none of its code
is in this repository. Give the path of a checkout (the directory holding ``Elastic02.py``)
with ``--ln PATH`` or the environment variable ``LEARNINGNETWORKS``. Its own requirements
(numpy, pandas < 3, numba, jax, matplotlib) must be installed beside clnet; see
docs/LEARNINGNETWORKS.md, which also says which fix the shipped code needs to run at all.

    clnet scene export random --size 500 --seed 0 > random500.json
    python benchmarks/compare_learningnetworks.py random500.json --ln PATH \\
        --steps 100 --alpha 0.5 --eta 1.0 --out ln_curve.jsonl

What maps to what (clnet scene -> LearningNetworks ``Elastic02.Elastic``):

- node positions -> ``nodes``; edges (i, j) -> ``edges`` (EI, EJ);
- stiffness k -> ``KS``; rest length l + L -> ``RLS`` (it has one rest length per edge, no
  spring/turnbuckle split; its energy is 1/2 KS (s - RLS)^2, clnet's linear law);
- frame-fixed DOFs -> ``boundary`` (a ``Node`` per node with any fixed axis, ``fixed`` per axis,
  held at the reference position in every state);
- a task's inputs -> ``NodeTask.sourcenodes`` (per node, ``fixed`` per axis), its outputs ->
  ``targetnodes``; one IOpair (input positions, target positions), ``postype="absolute"``;
  its clamped outputs are eta * target + (1 - eta) * free = x_F + eta (x_D - x_F), as clnet's;
- edges that are not tunable -> ``fixededges`` (their dk is set to 0);
- k range: LearningNetworks clips every k to ``clip = [lo, hi]`` after each update (its
  default [0.5, 1.5] for every edge); ``--clip LO HI`` sets one range for all, ``--clip-scene``
  passes the scene's per-edge ``k_range`` of the tunable edges as two arrays (np.clip takes
  them).

What cannot be mapped (refused with a message): tension-only and cubic edges, torsion
springs, external loads, 1-D or 3-D scenes (its node tasks are written for 2-D), force
outputs, relative tasks, an input or output on a node the frame holds on some axis. Not
mapped either: edges learning L and k at once (its update takes one rule, KS or RLS), and
clnet's warm starts (it starts the free and the clamped relax from its frame-only
equilibrium; the minima are the same, the check lines show it). A task node held on one
axis only is mapped per axis (``NodeTask.fixed``).

Output: JSON lines to ``--out``: one ``run`` line (the mapping, options, versions), one
``check`` line per evaluation with clnet's physics (their free state against clnet's
relax of a Network with their k, l, L: the max |dx| and both codes' output errors), one
``step`` line per learning step, and a closing ``summary``. ``error`` is clnet's output
error (physics_server.measure.Physics.output_error: the Euclidean norm of x_out - x_D over
the task's output DOFs) of *their* free state; ``loss`` is theirs (the sum of squares of the
same residual, so error = sqrt(loss)); ``cost`` is their contrast U_C - U_F.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
import types
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

ENV_VAR = "LEARNINGNETWORKS"


# --- loading their code ---------------------------------------------------------------------
def import_learningnetworks(path: str, x64: bool = False):
    """Import ``LearningNetworks.Elastic02`` and ``.NodeTask``, ``.Node`` from the checkout at
    ``path``. Their modules import each other as the package ``LearningNetworks``, so the
    checkout's parent goes on sys.path (through a symlink when the directory has another name).
    ``x64``: jax in float64 (its default, as shipped, is float32)."""
    root = Path(path).resolve()
    if not (root / "Elastic02.py").is_file():
        raise SystemExit(f"{root}: not a LearningNetworks checkout (no Elastic02.py)")
    if root.name == "LearningNetworks":
        parent = root.parent
    else:
        parent = Path(tempfile.mkdtemp(prefix="ln-path-"))
        (parent / "LearningNetworks").symlink_to(root, target_is_directory=True)
    sys.path.insert(0, str(parent))
    os.environ.setdefault("MPLBACKEND", "Agg")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")   # no probing for accelerators at start
    import jax
    if x64:
        jax.config.update("jax_enable_x64", True)
    # pandas' FutureWarning and SettingWithCopyWarning on their history rows, every step
    warnings.filterwarnings("ignore", category=FutureWarning)
    warnings.filterwarnings("ignore", module=r"LearningNetworks\.")
    from LearningNetworks import Elastic02
    from LearningNetworks.Node import Node
    from LearningNetworks.NodeTask import NodeTask
    return types.SimpleNamespace(Elastic=Elastic02.Elastic, Node=Node, NodeTask=NodeTask,
                                 optimize=sys.modules["LearningNetworks.utils.optimize"], jax=jax)


def checkout_state(path: str) -> dict:
    """The checkout's git commit and its local changes (``git diff``), when it is a git work
    tree; the diff is the record of what was changed to make it run."""
    import subprocess

    def git(*cmd):
        try:
            out = subprocess.run(["git", "-C", str(path), *cmd], check=False, capture_output=True,
                                 text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout if out.returncode == 0 else None
    commit = git("rev-parse", "HEAD")
    return {"commit": commit.strip() if commit else None, "diff": git("diff")}


# --- the conversion -------------------------------------------------------------------------
def check_convertible(scene, task) -> None:
    net = scene.network
    d = net.positions.shape[1]
    problems = []
    if d != 2:
        problems.append(f"dimension {d} (LearningNetworks' node tasks are 2-D)")
    if np.any(net.tension_only):
        problems.append(f"{int(net.tension_only.sum())} tension-only edges (it has linear springs only)")
    if np.any(net.k3 != 0):
        problems.append(f"{int((net.k3 != 0).sum())} cubic edges (it has linear springs only)")
    if len(net.triplets):
        problems.append(f"{len(net.triplets)} torsion springs")
    if net.load is not None and np.any(net.load != 0):
        problems.append("external loads")
    if getattr(task, "forces", ()):
        problems.append("force outputs (its node tasks have position outputs; its edge tasks are strains)")
    if getattr(task, "relative", False):
        problems.append("a relative task (its NodeTask has postype='relative', not mapped here)")
    for kind, items in (("input", task.inputs), ("output", task.outputs)):
        for node, axis, _ in items:
            if net.fixed[int(node)].any():
                problems.append(f"{kind} on node {node}, which the frame holds (it keeps boundary and "
                                "task nodes apart)")
    if problems:
        raise SystemExit("cannot map this scene to LearningNetworks: " + "; ".join(problems))


def _node_groups(items, positions):
    """Per node (in first-seen order): the held axes and a (d,) position (held values where
    given, the reference position on axes the task leaves free)."""
    nodes: list[int] = []
    fixed: dict[int, np.ndarray] = {}
    pos: dict[int, np.ndarray] = {}
    d = positions.shape[1]
    for node, axis, value in items:
        node = int(node)
        if node not in fixed:
            nodes.append(node)
            fixed[node] = np.zeros(d, dtype=bool)
            pos[node] = positions[node].astype(float).copy()
        fixed[node][int(axis)] = True
        pos[node][int(axis)] = float(value)
    return nodes, np.array([fixed[i] for i in nodes]), np.array([pos[i] for i in nodes])


def to_learningnetworks(ln, scene, task, alpha: float, eta: float):
    """An ``Elastic`` with the scene's network, frame and task, KS = k and RLS = l + L, relaxed
    to its equilibrium (frame only) from the reference positions. Returns (elastic, mapping)."""
    net = scene.network
    x = np.asarray(net.positions, dtype=float)
    boundary = [ln.Node(int(i), x[i].copy(), fixed=net.fixed[i].copy())
                for i in np.flatnonzero(net.fixed.any(axis=1))]
    src, src_fixed, src_pos = _node_groups(task.inputs, x)
    tgt, tgt_fixed, tgt_pos = _node_groups(task.outputs, x)
    ntask = ln.NodeTask(sourcenodes=src, targetnodes=tgt, IOpairs=[(src_pos.tolist(), tgt_pos.tolist())],
                        postype="absolute", fixed=(src_fixed, tgt_fixed), dim=x.shape[1])
    e = ln.Elastic(nodes=x.copy(), edges=np.asarray(net.edges, dtype=np.int64), boundary=boundary,
                   tasks=[ntask])
    # its setters re-relax from the last equilibrium; set both, then relax once from the start
    e._KS = np.asarray(net.k, dtype=float).copy()
    e._RLS = np.asarray(net.rest_length, dtype=float).copy()
    e.x0 = e.eq_state(x.copy())
    e.alpha, e.eta = float(alpha), float(eta)
    tunable = np.zeros(net.n_edges, dtype=bool)
    tunable[np.asarray(scene.tunable, dtype=np.int64)] = True
    e.fixededges = np.flatnonzero(~tunable).tolist()
    mapping = {
        "nodes": int(x.shape[0]), "edges": int(net.n_edges), "dim": int(x.shape[1]),
        "boundary_nodes": len(boundary), "sources": src, "source_fixed": src_fixed.tolist(),
        "targets": tgt, "target_fixed": tgt_fixed.tolist(), "fixededges": len(e.fixededges),
        "KS": "k", "RLS": "l + L", "postype": "absolute",
    }
    return e, mapping


def scene_clip(scene) -> list:
    """[lo (E,), hi (E,)]: the scene's k_range on its tunable edges (all of which learn k here,
    whatever the scene's ``learns`` says), k itself on the others."""
    net = scene.network
    lo, hi = np.array(net.k, dtype=float), np.array(net.k, dtype=float)
    ranges = getattr(scene, "k_range", ())
    if not ranges:
        raise SystemExit("--clip-scene: this scene has no k_range (scene format 1)")
    for e, (a, b) in zip(scene.tunable, ranges):
        lo[int(e)], hi[int(e)] = a, b
    return [lo, hi]


# --- clnet's side ---------------------------------------------------------------------------
def clnet_error(task, x) -> float:
    """clnet's output error of positions x (n, d), as physics_server.measure.Physics.output_error
    defines it for position outputs: the Euclidean norm of x_out - x_D over the output DOFs."""
    return float(np.linalg.norm([x[int(node), int(axis)] - float(target) for node, axis, target in task.outputs]))


def clnet_free(scene, task, k, rest, ftol: float):
    """clnet's free state of ``scene`` with stiffness k and rest length ``rest`` (l kept, L = rest - l;
    range checks do not apply: this is an evaluation, not a training)."""
    from physics_server.solvers import relax
    net = scene.network
    L = np.asarray(rest, dtype=float) - net.l
    evalnet = replace(net, k=np.asarray(k, dtype=float), L=L,
                      L_min=np.minimum(net.L_min, L), L_max=np.maximum(net.L_max, L))
    result = relax(evalnet, scene.free_hold(task), method="auto", ftol=ftol)
    if not result.success:
        raise RuntimeError(f"clnet's free relax did not converge: {result.message}")
    return result


def their_fmax(ln, e, pos_flat, held_flat, k, rest) -> float:
    """Largest force component (their gradient) on the DOFs their relax leaves free, at
    stiffness k and rest length ``rest``: their FIRE stops at max |F| < 1e-5 or after
    10,000 iterations without saying which."""
    g = np.array(ln.optimize.JXGrad(np.asarray(pos_flat), np.asarray(k), np.asarray(rest), e.EI, e.EJ),
                 dtype=float)
    g[held_flat] = 0.0
    return float(np.max(np.abs(g)))


def energy64(pos_flat, k, rest, e) -> float:
    """Their energy, 1/2 sum k (s - RLS)^2, in float64 numpy (theirs is jax, float32 as shipped)."""
    x = np.asarray(pos_flat, dtype=float).reshape(-1, e.dim)
    s = np.linalg.norm(x[e.EJ] - x[e.EI], axis=1)
    return float(0.5 * np.sum(np.asarray(k, float) * (s - np.asarray(rest, float)) ** 2))


def held_dofs(e, task, clamped: bool) -> np.ndarray:
    d = e.dim
    held = [bn.index * d + a for bn in e.boundary for a in range(d) if bn.fixed[a]]
    sf, tf = task.fixed
    held += [n * d + a for n, f in zip(task.sourcenodes, sf) for a in range(d) if f[a]]
    if clamped:
        held += [n * d + a for n, f in zip(task.targetnodes, tf) for a in range(d) if f[a]]
    return np.array(sorted(set(held)), dtype=np.int64)


def check_line(ln, scene, task, e, ntask, step, k, rest, fs_flat, ftol, label):
    """Their free state (fs_flat, at k and rest) against clnet's relax of the same network."""
    n, d = scene.network.positions.shape
    t0 = time.perf_counter()
    ours = clnet_free(scene, task, k, rest, ftol)
    ours_s = time.perf_counter() - t0
    theirs = np.asarray(fs_flat, dtype=float).reshape(n, d)
    dx = np.abs(theirs - ours.x)
    return {"kind": "check", "label": label, "step": step,
            "max_abs_dx": float(dx.max()), "rms_dx": float(np.sqrt(np.mean(dx ** 2))),
            "error_theirs": clnet_error(task, theirs), "error_clnet": clnet_error(task, ours.x),
            "their_free_fmax": their_fmax(ln, e, fs_flat, held_dofs(e, ntask, clamped=False), k, rest),
            "clnet_fmax": float(ours.fmax), "clnet_method": ours.method, "clnet_relax_s": ours_s,
            "k_min": float(np.min(k)), "k_max": float(np.max(k))}


def tight_check(ln, scene, task, e, ntask, atol: float, ftol: float) -> dict:
    """The conversion's independent check: their own FIRE (``utils/optimize.optimize_fire``,
    their energy and gradient) run on from their free state to ``atol`` instead of the 1e-5
    their ``CalcState`` fixes, against clnet's free relax of the same k, l, L. With float64 jax
    (``--x64``) the two meet to about atol; in float32 their forces stop near 4e-6."""
    n, d = scene.network.positions.shape
    held = held_dofs(e, ntask, clamped=False)
    fs = np.asarray(e.free_state(0), dtype=float)
    params = [e.KS, e.RLS, e.EI, e.EJ, e.BIJ, e.dim, e.Epow, e.lnorm, held.tolist()]
    t0 = time.perf_counter()
    x, _, iters = ln.optimize.optimize_fire(fs, ln.optimize.JErg, ln.optimize.JXGrad, params, atol=atol, dt=0.02)
    their_s = time.perf_counter() - t0
    x = np.asarray(x, dtype=float)
    ours = clnet_free(scene, task, e.KS, e.RLS, ftol)
    return {"kind": "check", "label": "start-tight", "step": 0, "their_atol": atol, "their_iterations": int(iters),
            "their_fire_s": their_s, "their_free_fmax": their_fmax(ln, e, x, held, e.KS, e.RLS),
            "max_abs_dx": float(np.abs(x.reshape(n, d) - ours.x).max()),
            "max_abs_dx_shipped_atol": float(np.abs(fs.reshape(n, d) - ours.x).max()),
            "error_theirs": clnet_error(task, x.reshape(n, d)), "error_clnet": clnet_error(task, ours.x),
            "clnet_fmax": float(ours.fmax), "clnet_method": ours.method}


# --- the run --------------------------------------------------------------------------------
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scene", help="a clnet scene file (clnet scene export ...) or a built-in scene name")
    p.add_argument("--ln", default=os.environ.get(ENV_VAR),
                   help=f"LearningNetworks checkout (default: ${ENV_VAR})")
    p.add_argument("--size", type=int, default=None, help="for a built-in `random` scene")
    p.add_argument("--seed", type=int, default=None, help="for a built-in scene")
    p.add_argument("--task", default=None, help="task name or index (default: the first)")
    p.add_argument("--task-set", default=None)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--alpha", type=float, default=None,
                   help="their alpha, passed as is: dk = -alpha [(s_C - RLS)^2 - (s_F - RLS)^2] "
                        "(= clnet's alpha_k / 2); default: the scene's alpha")
    p.add_argument("--eta", type=float, default=None, help="nudge (default: the scene's eta)")
    p.add_argument("--clip", type=float, nargs=2, default=(0.5, 1.5), metavar=("LO", "HI"),
                   help="their k range for every edge (their default: 0.5 1.5)")
    p.add_argument("--clip-scene", action="store_true",
                   help="use the scene's per-edge k_range instead (scene format 2)")
    p.add_argument("--check-every", type=int, default=10,
                   help="compare their free state with clnet's every N steps (0: start and end only)")
    p.add_argument("--ftol", type=float, default=1e-10, help="clnet's relax tolerance in the checks")
    p.add_argument("--tight-atol", type=float, default=1e-10,
                   help="before training, run their FIRE on to this force tolerance and compare with "
                        "clnet (0: skip); meaningful with --x64")
    p.add_argument("--x64", action="store_true", help="jax in float64 (as shipped it runs float32)")
    p.add_argument("--rng-seed", type=int, default=0,
                   help="numpy's global seed (their eq_state jiggles nodes with np.random on a NaN)")
    p.add_argument("--out", required=True, help="JSON lines file to write")
    args = p.parse_args(argv)
    if not args.ln:
        p.error(f"give the LearningNetworks checkout with --ln or ${ENV_VAR}")

    from physics_server.scenes import load_scene
    scene = load_scene(args.scene, size=args.size, seed=args.seed)
    tasks = scene.tasks(args.task_set)
    if args.task is None:
        task = tasks[0]
    else:
        task = scene.task(int(args.task) if args.task.isdigit() else args.task, args.task_set)
    check_convertible(scene, task)
    defaults = scene.defaults or {}
    alpha = float(args.alpha if args.alpha is not None else defaults.get("alpha", 0.5))
    eta = float(args.eta if args.eta is not None else defaults.get("eta", 1.0))

    np.random.seed(args.rng_seed)
    ln = import_learningnetworks(args.ln, x64=args.x64)
    with open(args.out, "w", encoding="utf-8") as out:
        def emit(rec):
            out.write(json.dumps(rec) + "\n")
            out.flush()
        run(args, scene, task, alpha, eta, ln, emit)
    return 0


def run(args, scene, task, alpha, eta, ln, emit) -> None:
    """The learning run and its checks, written line by line through ``emit``."""
    t0 = time.perf_counter()
    e, mapping = to_learningnetworks(ln, scene, task, alpha, eta)
    setup_s = time.perf_counter() - t0
    ntask = e.tasks[0]
    clip = scene_clip(scene) if args.clip_scene else list(args.clip)
    emit({"kind": "run", "scene": scene.name, "description": scene.description, "task": task.name,
          "steps": args.steps, "alpha": alpha, "alpha_k_equivalent": 2 * alpha, "eta": eta,
          "clip": "scene k_range" if args.clip_scene else list(args.clip), "rule": "KS", "x64": bool(args.x64), "mapping": mapping,
          "learningnetworks": checkout_state(args.ln), "setup_s": setup_s,
          "python": platform.python_version(), "numpy": np.__version__,
          "jax": ln.jax.__version__, "jax_dtype": str(ln.jax.numpy.zeros(1).dtype)})

    if args.tight_atol > 0:
        c = tight_check(ln, scene, task, e, ntask, args.tight_atol, args.ftol)
        emit(c)
        print(f"free state, their FIRE to {args.tight_atol:g}: max |dx| against clnet {c['max_abs_dx']:.3g} "
              f"({c['their_iterations']} iterations, their fmax {c['their_free_fmax']:.3g}); at their "
              f"shipped 1e-5: {c['max_abs_dx_shipped_atol']:.3g}", flush=True)
    hold_free = held_dofs(e, ntask, clamped=False)
    hold_clamped = held_dofs(e, ntask, clamped=True)
    wall = cpu = 0.0   # wall time, and this process's CPU time (all threads; a shared machine's wall is noisy)
    first = last = None
    checks = []
    for step in range(args.steps):
        t, c0 = time.perf_counter(), time.process_time()
        e.learning_step(taskIndex=0, pairIndex=0, rule="KS", clip=clip)
        dt, dcpu = time.perf_counter() - t, time.process_time() - c0
        wall += dt
        cpu += dcpu
        row = e.history.loc[e.currentstep]
        fs = np.asarray(json.loads(row.FS), dtype=float)
        cs = np.asarray(json.loads(row.CS), dtype=float)
        k_before = np.asarray(json.loads(row.KS), dtype=float)
        rest = np.asarray(json.loads(row.RLS), dtype=float)
        n, d = scene.network.positions.shape
        rec = {"kind": "step", "step": step, "error": clnet_error(task, fs.reshape(n, d)),
               "loss": float(row.loss), "cost": float(row.cost),
               "cost_f64": energy64(cs, k_before, rest, e) - energy64(fs, k_before, rest, e),
               "wall_s": dt, "wall_total_s": wall, "cpu_s": dcpu,
               "free_fmax": their_fmax(ln, e, fs, hold_free, k_before, rest),
               "clamped_fmax": their_fmax(ln, e, cs, hold_clamped, k_before, rest),
               "k_min": float(e.KS.min()), "k_max": float(e.KS.max()),
               "dk_norm": float(np.linalg.norm(np.asarray(e.KS, float) - k_before)),
               "stopped": bool(e.stop_train)}
        emit(rec)
        first = rec if first is None else first
        last = rec
        print(f"step {step:4d}  error {rec['error']:.6g}  cost {rec['cost']:.4g}  {dt:.2f} s", flush=True)
        if (step == 0) or (args.check_every and step % args.check_every == 0):
            c = check_line(ln, scene, task, e, ntask, step, k_before, rest, fs, args.ftol,
                           "start" if step == 0 else "during")
            emit(c)
            checks.append(c)
        if e.stop_train:
            break

    # the learned stiffnesses: their free state and clnet's, after the last update
    t = time.perf_counter()
    fs_end = e.free_state(0)
    end_s = time.perf_counter() - t
    c = check_line(ln, scene, task, e, ntask, e.currentstep + 1, np.asarray(e.KS, float),
                   np.asarray(e.RLS, float), fs_end, args.ftol, "learned")
    c["their_free_s"] = end_s
    emit(c)
    checks.append(c)
    emit({"kind": "summary", "steps_run": e.currentstep + 1, "error_first": first["error"],
          "error_last_step": last["error"], "error_learned_theirs": c["error_theirs"],
          "error_learned_clnet": c["error_clnet"], "cost_first": first["cost"], "cost_last": last["cost"],
          "wall_total_s": wall, "wall_per_step_s": wall / max(1, e.currentstep + 1),
          "cpu_total_s": cpu,
          "max_abs_dx_over_checks": max(ch["max_abs_dx"] for ch in checks),
          "k_learned": np.asarray(e.KS, float).tolist()})
    print(f"error {first['error']:.6g} -> {c['error_theirs']:.6g} (theirs), {c['error_clnet']:.6g} "
          f"(their k in clnet's physics); max |dx| over checks "
          f"{max(ch['max_abs_dx'] for ch in checks):.3g}; {wall:.1f} s")


if __name__ == "__main__":
    sys.exit(main())
