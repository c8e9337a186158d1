"""The motion divider (paper Sec. III): two spring-turnbuckle edges in series, hanging.

1-D, axis "y" measured downward from the fixed top node (y = 0), as in the paper. Node 1
is the output y1, node 2 the input y2 (held in both states). Equal k and l, so force
balance k (y1 - l - L1) = k (y2 - y1 - l - L2) gives y1 = y2/2 + (L1 - L2)/2, and the task
y1_D = y2/2 + a is learned when (L1 - L2)/2 = a.

Lab units: k = 13 N/cm, l = 5.5 cm, L in [12, 16] cm, half-turn 0.079 cm. y2 = 50 cm
stretches each edge about 5.5 cm at L = 14 cm, so both springs stay in tension over the
whole turnbuckle range (tension = k (y2 - 2 l - L1 - L2) / 2 >= 45 N): a linear law is
then exact for these extension springs, and the scene solves with the exact linear method.
Gravity on the keyrings (grams, ~1e-2 N) would shift y1 by ~1e-3 cm: left out.

With the defaults (the first trial's alpha = 0.16, eta = 1, a half-turn quantum) the run
stops by updates-zero above its 0.1 cm threshold, and says so: dL1 = -dL2 = alpha eta e
moves a turnbuckle only while |dL| >= 0.0395 cm (half a half-turn), i.e. while the error
e >= 0.0395 / 0.16 = 0.247 cm, so it stalls between 0.247 - 0.079 and 0.247 cm (0.183 cm
from L1 = L2 = 14). The paper's lab halts the same way ("when rest length updates average
to zero over two learning steps", the rule it states for its trainings), and its first
trial's fit gave a = 2.25 for the true 2.00: the same quarter centimetre. Reaching 0.1 cm takes alpha >= 0.395 (the later
trials' 0.40 and 0.48 converge) or continuous turnbuckles (--no-quantize).

Task set ``relative`` (paper, Appendix F): the input and the target as displacements from
the rest state (y1_0 = l + L1, y2_0 = 2 l + L1 + L2): y2 = y2_0 + A, y1_D = y1_0 + B. With
rest lengths y1_F - y1_0 = A/2 whatever L is: the updates dL1 = -dL2 = alpha eta (B - A/2)
never change and the error never falls. With stiffnesses (``--learn k``) y1_F - y1_0 =
A k2 / (k1 + k2): learned when k2 / (k1 + k2) = B / A.
"""
from __future__ import annotations

from ..network import make_network
from .model import Scene, Task

K, L_REST, L_MIN, L_MAX, HALF_TURN = 13.0, 5.5, 12.0, 16.0, 0.079
Y2 = 50.0
L_START = 14.0
TRIALS = ((2.00, 0.16), (-1.00, 0.32), (0.70, 0.48), (-1.20, 0.40))  # (a, alpha), paper's table
REL_A, REL_B = 2.0, 0.5  # relative task: input 2 cm below its rest position, output 0.5 cm below its own


def task_name(a: float) -> str:
    return f"a={a:.2f}"


def build() -> Scene:
    L = [L_START, L_START]
    y1 = 0.5 * Y2  # free state at L1 = L2
    net = make_network([[0.0], [y1], [Y2]], [[0, 1], [1, 2]], k=K, l=L_REST, L=L,
                       L_min=L_MIN, L_max=L_MAX, fixed=[[True], [False], [False]])
    task_sets = {task_name(a): [Task(task_name(a), inputs=[(2, 0, Y2)], outputs=[(1, 0, 0.5 * Y2 + a)])]
                 for a, _ in TRIALS}
    task_sets["relative"] = [Task("relative", inputs=[(2, 0, REL_A)], outputs=[(1, 0, REL_B)], relative=True)]
    trials = [{"task_set": task_name(a), "alpha": alpha} for a, alpha in TRIALS]
    return Scene(
        name="motion-divider",
        description="Two spring-turnbuckle edges in series hanging from a fixed top node (y down "
                    "from it): input y2 held, output y1; learns y1 = y2/2 + a (paper Sec. III).",
        network=net, units={"length": "cm", "force": "N"}, task_sets=task_sets,
        default_task_set=task_name(TRIALS[0][0]), tunable=[0, 1],
        defaults={"alpha": TRIALS[0][1], "eta": 1.0, "steps": 60, "ftol": 1e-10,
                  "quantum": HALF_TURN, "noise": 0.1, "error_threshold": 0.1, "trials": trials},
        initial={"method": "fixed"},
        goal={"description": "(L1 - L2)/2 = a of the task set; only the difference is learned"},
        axes=("y",), node_names={"top": 0, "y1": 1, "y2": 2}, edge_names={"L1": 0, "L2": 1},
    )
