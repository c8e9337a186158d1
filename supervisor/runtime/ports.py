"""The two ports of the ``Trainer``, as typing Protocols: the physics and the transport.

``physics_server.measure.Physics`` (in process) and ``supervisor.runtime.bus.RemotePhysics``
(the physics server over Zenoh) both satisfy ``PhysicsPort``; ``InProcTransport`` and
``BusTransport`` both satisfy ``Transport``. tests/test_ports.py checks the signatures, so
the bus port cannot drift from the in-process one.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping, Optional, Protocol, Sequence, runtime_checkable

import numpy as np

from edge_agent.protocol import Message


@runtime_checkable
class ResultView(Protocol):
    """What the Trainer reads of a solver's result."""

    fmax: float
    nit: int
    message: str


@runtime_checkable
class StateView(Protocol):
    """What the Trainer reads of a relaxed state."""

    kind: str
    task: str
    energy: float
    s_measured: np.ndarray
    result: Any  # a ResultView
    eta: Optional[float]
    alignment: Optional[float]  # a clamped state's, when asked for with align_alpha


@runtime_checkable
class NetworkView(Protocol):
    """The turnbuckle lengths and their ranges, every edge (tunable or not)."""

    L: np.ndarray
    L_min: np.ndarray
    L_max: np.ndarray


@runtime_checkable
class PhysicsPort(Protocol):
    """The physics as the learning loop uses it.

    Optional: ``relax_free_then_clamped(task, eta, next_task=None, **relax_clamped's options)``
    returning ``(relax_free(task), ahead)``, where ``ahead.result()`` is ``relax_clamped(task,
    free, eta, ...)``. A port that has it (the bus's) is asked for both before the free barrier
    and for ``result()`` after it: it may relax the clamped state meanwhile, and its lengths go
    out only once every edge has its free length (the bus: on the free barrier the physics
    server counts, PROTOCOL.md section 5); ``next_task``, the next step's, for a port that may
    relax that step's free state early. Optional too: ``relax_free_ahead(step, task)``, called last
    in a step that the halting rules let go on: the next step's free relax, asked for then
    and delivered only by that step's own request.
    """

    tunable: np.ndarray  # indices of the tunable edges, scene order
    net: Any  # a NetworkView
    ftol: float  # the fmax relaxations reach (read and set: calibration tightens it)
    learns: tuple  # per tunable edge: "L", "k" or "both" (the scene's)
    k_min: np.ndarray  # per tunable edge: the stiffness range of an edge that learns k
    k_max: np.ndarray

    @property
    def tunable_L(self) -> np.ndarray: ...

    @property
    def tunable_k(self) -> np.ndarray: ...

    @property
    def springs(self) -> tuple[np.ndarray, np.ndarray]:
        """(K,) natural lengths l and tension-only flags of the tunable springs."""

    def set_tunable_k(self, values: Mapping[int, float]) -> None: ...

    def begin_step(self, step: int, token: str = "") -> None:
        """Requests that follow belong to ``step``; ``token`` makes their ids (a remote port
        tags its messages with both; ``protocol.request_id``)."""

    def set_tunable_L(self, values: Mapping[int, float] | Sequence[float]) -> None:
        """The L the agents reached: edge -> L, or K values in ``tunable`` order."""

    def calibrate(self, task: Any, eta: float, rel: float = 1e-6) -> Any: ...

    def relax_free(self, task: Any, ftol: Optional[float] = None, measure: bool = True,
                   remember: bool = True) -> Any: ...

    def relax_clamped(self, task: Any, free: Any, eta: float, ftol: Optional[float] = None,
                      measure: bool = True, align_alpha: Optional[float] = None,
                      align_alpha_k: Optional[float] = None) -> Any: ...

    def output_residual(self, task: Any, state: Any, measured: bool = True) -> np.ndarray: ...

    def output_error(self, task: Any, state: Any, measured: bool = True) -> float: ...

    def contrast(self, free: Any, clamped: Any) -> float: ...

    def slack_tunable(self, *states: Any) -> list[int]: ...

    def alignment(self, task: Any, free: Any, update: Any, update_k: Any = None) -> float: ...


@runtime_checkable
class Transport(Protocol):
    def exchange(self, messages: Sequence[Message],
                 resend: Optional[Callable[[list[str]], None]] = None) -> list[Message]:
        """Deliver each message to its edge's agent; return one reply per message. ``resend``:
        how to reach edges that stay silent, instead of putting their requests again (the
        temporal rule's samples come from the physics server only); in process none is."""
