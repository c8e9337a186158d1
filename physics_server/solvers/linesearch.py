"""Step-length interpolation shared by the line searches (Nocedal & Wright, section 3.5)."""
from __future__ import annotations

import math


def cubic_step(a: float, fa: float, da: float, b: float, fb: float, db: float,
               keep: float = 0.1) -> float:
    """Minimiser of the cubic through (phi, phi') at a and b, kept inside [a, b] at least
    ``keep`` of its width from either end; the midpoint when the cubic has no usable
    minimum there or a value is not finite."""
    lo, hi = min(a, b), max(a, b)
    width = hi - lo
    mid = 0.5 * (a + b)
    if not all(math.isfinite(v) for v in (fa, da, fb, db)) or width == 0:
        return mid
    d1 = da + db - 3.0 * (fa - fb) / (a - b)
    disc = d1 * d1 - da * db
    if disc < 0:
        return mid
    d2 = math.copysign(math.sqrt(disc), b - a)
    denom = db - da + 2.0 * d2
    if denom == 0:
        return mid
    t = b - (b - a) * (db + d2 - d1) / denom
    if not math.isfinite(t) or t < lo + keep * width or t > hi - keep * width:
        return mid
    return t
