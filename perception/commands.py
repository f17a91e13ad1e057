"""The paper's six high-level commands, in its order (DESIGN.md)."""
from __future__ import annotations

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
