"""The paper's six high-level commands, in its order (DESIGN.md)."""
from __future__ import annotations

import math

COMMANDS: tuple[str, ...] = (
    "turn_left",
    "turn_right",
    "go_straight",
    "follow_lane",
    "change_lane_left",
    "change_lane_right",
)
INTERSECTION_COMMANDS = COMMANDS[:3]
MULTILANE_COMMANDS = COMMANDS[3:]


def command_id(command: str | int) -> int:
    """Command name or id -> id in 0..5; raises ValueError naming the bad value."""
    if isinstance(command, bool):
        raise ValueError(f"unknown command {command!r}; expected one of {COMMANDS} or 0..5")
    if isinstance(command, (int,)) or (hasattr(command, "__index__") and not isinstance(command, str)):
        i = int(command)
        if 0 <= i < len(COMMANDS):
            return i
        raise ValueError(f"unknown command id {i}; expected 0..{len(COMMANDS) - 1} ({', '.join(COMMANDS)})")
    if isinstance(command, str):
        if command in COMMANDS:
            return COMMANDS.index(command)
        if command.isdigit():
            return command_id(int(command))
        raise ValueError(f"unknown command {command!r}; expected one of: {', '.join(COMMANDS)}")
    raise ValueError(f"unknown command {command!r} of type {type(command).__name__}; expected a name or an id")


def command_name(command: str | int) -> str:
    """Command name or id -> name."""
    return COMMANDS[command_id(command)]


def command_value_pairs(items, setting: str, low: float, high: float, what: str,
                        low_inclusive: bool = True) -> tuple[tuple[str, float], ...]:
    """A per-command setting given as ((command, number), ...) (lists allowed, as from JSON) ->
    the same as a tuple of (name, float) pairs. Raises ValueError naming `setting` for a malformed
    pair, an unknown command, a command named twice, or a number outside [low, high] (`low`
    excluded unless low_inclusive; `what` describes the allowed values in the message)."""
    pairs = []
    for item in items:
        if not isinstance(item, (tuple, list)) or len(item) != 2:
            raise ValueError(f"{setting}: expected (command, value) pairs, got {item!r}")
        cmd, v = item
        if cmd not in COMMANDS:
            raise ValueError(f"{setting}: unknown command {cmd!r}; commands: {', '.join(COMMANDS)}")
        ok = (not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) and v <= high
              and (v >= low if low_inclusive else v > low))
        if not ok:
            raise ValueError(f"{setting}: the value of {cmd} must be {what}, got {v!r}")
        pairs.append((str(cmd), float(v)))
    if len({c for c, _ in pairs}) != len(pairs):
        raise ValueError(f"{setting}: a command is named twice in {items!r}")
    return tuple(pairs)
