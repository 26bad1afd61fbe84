"""What a robot id is: the team link's names of robots, also kept in snapshots (provenance).

Its own module so that the daemon without a team link (which does not load
:mod:`slam_core.team`) can check the ids in a snapshot by the same rule.
"""

from __future__ import annotations

#: Maximum UTF-8 length of a robot id, bytes.
MAX_ID_BYTES = 16


def id_problem(value: str) -> str | None:
    """Why ``value`` cannot be a robot id, or None (1..16 bytes of printable UTF-8)."""
    try:
        raw = value.encode("utf-8")
    except UnicodeEncodeError:
        return "is not encodable as UTF-8"
    if not 1 <= len(raw) <= MAX_ID_BYTES:
        return f"must be 1..{MAX_ID_BYTES} bytes of UTF-8, got {len(raw)}"
    if not value.isprintable():
        return f"must be printable, got {value!r}"
    return None
