"""A measured service for the physics server process (`python -m physics_server --lab BENCH`).

``hosted_service("rehearsal", run, scene, seed, record_dir, ["size=1200x900", "fault=3:extra"])``:
the ``MeasuredService`` of a ``RehearsalBench`` (the only bench that needs no person at the
server's terminal; a person's bench runs in process, `clnet lab SCENE`). Options:
``size=WxH`` (camera pixels), ``rotation=DEG``, ``fault=N:extra|missing`` (repeatable: frame
N is bad), ``slip=LENGTH`` (the turnbuckles end up off by N(0, slip^2) from what the
operators report), ``lazy=N`` (the first N turns reported are not made until asked
again), ``retries=N`` (photos refused and taken again before a phase fails; default 0,
so that a rehearsed bad frame fails its phase), ``joints=yes|no``. A bad option raises ``ValueError`` naming it.
"""
from __future__ import annotations

from typing import Iterable, Optional

BENCHES = ("rehearsal",)
DEFAULT_SIZE = (1200, 900)


def rehearsal_options(pairs: Iterable[str]) -> dict:
    out: dict = {"size": DEFAULT_SIZE, "faults": {}}
    for pair in pairs or ():
        key, sep, value = str(pair).partition("=")
        try:
            if not sep:
                raise ValueError("not KEY=VALUE")
            if key == "size":
                w, h = value.lower().split("x")
                out["size"] = (int(w), int(h))
            elif key == "rotation":
                out["rotation_deg"] = float(value)
            elif key == "fault":
                n, kind = value.split(":")
                out["faults"][int(n)] = kind
            elif key == "slip":
                out["slip"] = float(value)
                if not (out["slip"] >= 0 and out["slip"] < float("inf")):
                    raise ValueError("a length >= 0")
            elif key == "retries":
                out["retries"] = int(value)
                if out["retries"] < 0:
                    raise ValueError("a count >= 0")
            elif key == "lazy":
                out["lazy"] = int(value)
                if out["lazy"] < 0:
                    raise ValueError("a count >= 0")
            elif key == "joints":
                if value not in ("yes", "no"):
                    raise ValueError("yes or no")
                out["joints"] = value == "yes"
            else:
                raise ValueError("unknown option (size, rotation, fault, slip, lazy, retries, joints)")
        except ValueError as exc:
            raise ValueError(f"lab option {pair!r}: {exc}") from None
    return out


def hosted_service(bench: str, run: str, scene, seed: int = 0, record_dir: Optional[str] = None,
                   options: Iterable[str] = ()):
    from .rehearsal import RehearsalBench
    from .service import MeasuredService
    if bench not in BENCHES:
        raise ValueError(f"unknown bench {bench!r} (one of {', '.join(BENCHES)})")
    return MeasuredService(run, scene, RehearsalBench(scene, seed=seed, **rehearsal_options(options)), record_dir)
