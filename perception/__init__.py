"""perception: camera model, self-supervised corridor labels, ContourDiff and its metrics.

Nothing in this package knows the simulator: it works on images, camera rigs and ego-frame
geometry (ISO 8855: x forward, y left, z up, metres, radians).
"""
from perception.commands import COMMANDS, command_id, command_name

__all__ = ["COMMANDS", "command_id", "command_name"]
