"""Whether a key expression a user typed (``lmsim echo KEY``, ``lmsim hz KEY``) can match anything of the
protocol: a typo (``sim/mesa``) would otherwise wait in silence for ever."""

from __future__ import annotations

import difflib

import zenoh

from lmsim_zenoh.core.options import UsageError
from lmsim_zenoh.wire import protocol as P

# Every key of the protocol as a key expression (a filter's keys with its name as one chunk), and the
# keys of lmsim itself that a user may look at.
_KEY_PATTERNS = tuple(f"{k}/*" if k in P.PER_FILTER else k for k in P.KEYS)
# ... and a fleet robot's own keys, robot/<id>/<key> (protocol.PER_ROBOT)
PROTOCOL_PATTERNS: tuple[str, ...] = _KEY_PATTERNS + tuple(
    f"{P.ROBOT}/*/{k}" for k in _KEY_PATTERNS if P.is_per_robot(k)) + (f"{P.NODES}/**", f"{P.HISTORY}/**")


def check_key(pattern: str, any_key: bool) -> None:
    """What echo and hz check of their KEY: a key expression, and with ``any_key`` false, one of the protocol."""
    if not any_key:
        check_protocol_key(pattern)
        return
    try:
        zenoh.KeyExpr(pattern)
    except Exception:
        raise UsageError(f"bad key expression {pattern!r}") from None


def check_protocol_key(pattern: str, option: str = "--any-key") -> None:
    """UsageError for a bad key expression, or one that matches no protocol key (with the closest keys)."""
    try:
        ke = zenoh.KeyExpr(pattern)
    except Exception:
        raise UsageError(f"bad key expression {pattern!r}") from None
    if any(ke.intersects(zenoh.KeyExpr(p)) for p in PROTOCOL_PATTERNS):
        return
    names = [p.replace("/*", "/<name>") if p.endswith("/*") else p for p in PROTOCOL_PATTERNS]
    close = difflib.get_close_matches(pattern, names, n=3, cutoff=0.5)
    hint = f"did you mean {' or '.join(close)}?" if close else f"the keys: {', '.join(names)}"
    raise UsageError(f"{pattern!r} matches no key of the protocol: {hint} ({option} for another application's key)")
