"""Injectable faults for the closed loop (camera and planner), selected by a short spec string.

    spec := "none" | fault ("," fault)*          e.g. "blank:0.1,noise:8,pitch:2"
    fault := "blank:P"      an all-black frame with probability P per policy step
           | "drop:P"       a dropped frame with probability P: the planner gets the previous
                            delivered frame again (None when there is none yet)
           | "noise:S"      Gaussian sensor noise, standard deviation S intensity units (0..255),
                            on every frame (rounded, clipped to uint8)
           | "pitch:D"      camera pitch error D degrees (down positive; e.g. 2 or -2): the frames
                            are rendered by a mis-mounted camera, the planner keeps the nominal rig
           | "deadline:MS"  a plan that takes longer than MS milliseconds (wall clock) is missed:
                            the step falls back to safe braking
           | "solver:P"     a forced solver failure with probability P per step (fallback)

Draws come from generators seeded by the episode seed, one per fault kind, so a setting is
reproducible and adding one fault does not change the draws of another. (A deadline depends on the
machine's speed and load, so it is the one fault that is not reproducible.)

Units: probabilities in [0, 1], intensity units, degrees at this interface only, milliseconds.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["FaultConfig", "FaultInjector", "parse_faults", "fault_label", "NO_FAULTS"]

_KINDS = {"blank": "blank", "drop": "drop", "noise": "noise", "pitch": "pitch_deg", "deadline": "deadline_ms",
          "solver": "solver"}


@dataclass(frozen=True)
class FaultConfig:
    blank: float = 0.0
    drop: float = 0.0
    noise: float = 0.0
    pitch_deg: float = 0.0
    deadline_ms: float | None = None
    solver: float = 0.0

    @property
    def any(self) -> bool:
        return self != FaultConfig()

    @property
    def camera(self) -> bool:
        """Does it change what the camera delivers?"""
        return bool(self.blank or self.drop or self.noise or self.pitch_deg)

    def to_dict(self) -> dict:
        return {"blank": self.blank, "drop": self.drop, "noise": self.noise, "pitch_deg": self.pitch_deg,
                "deadline_ms": self.deadline_ms, "solver": self.solver}


NO_FAULTS = FaultConfig()


def parse_faults(spec: str | None) -> FaultConfig:
    """A spec string (module docstring) -> FaultConfig; raises ValueError naming what is wrong."""
    if spec is None or spec.strip().lower() in ("", "none"):
        return NO_FAULTS
    values: dict = {}
    for part in spec.split(","):
        part = part.strip()
        if not part:
            continue
        if ":" not in part:
            raise ValueError(f"fault {part!r} needs a value (kind:value); kinds: {', '.join(_KINDS)}")
        kind, value = part.split(":", 1)
        kind = kind.strip().lower()
        if kind not in _KINDS:
            raise ValueError(f"unknown fault {kind!r}; expected one of: {', '.join(_KINDS)}")
        try:
            x = float(value)
        except ValueError:
            raise ValueError(f"fault {kind}: {value!r} is not a number") from None
        if not np.isfinite(x):
            raise ValueError(f"fault {kind}: value must be finite, got {value!r}")
        if kind in ("blank", "drop", "solver") and not 0.0 <= x <= 1.0:
            raise ValueError(f"fault {kind}: a probability in [0, 1], got {x}")
        if kind == "noise" and x < 0:
            raise ValueError(f"fault noise: the standard deviation must be >= 0, got {x}")
        if kind == "deadline" and x <= 0:
            raise ValueError(f"fault deadline: milliseconds > 0, got {x}")
        if kind == "pitch" and abs(x) > 20:
            raise ValueError(f"fault pitch: {x} degrees is not a mounting error (|pitch| <= 20)")
        if _KINDS[kind] in values:
            raise ValueError(f"fault {kind} given twice in {spec!r}")
        values[_KINDS[kind]] = x
    return FaultConfig(**values)


def fault_label(cfg: FaultConfig | str | None) -> str:
    """The canonical spec of a setting ("none", or its faults in a fixed order)."""
    if not isinstance(cfg, FaultConfig):
        cfg = parse_faults(cfg)
    parts = []
    for kind, attr in _KINDS.items():
        v = getattr(cfg, attr)
        if v is None or v == 0.0:
            continue
        parts.append(f"{kind}:{v:g}")
    return ",".join(parts) if parts else "none"


class FaultInjector:
    """Applies one FaultConfig to one episode (seeded)."""

    def __init__(self, config: FaultConfig | str | None = None, seed: int = 0):
        self.config = config if isinstance(config, FaultConfig) else parse_faults(config)
        s = int(seed) & 0xFFFFFFFF
        self._rng = {k: np.random.default_rng([s, 0xFA017, i]) for i, k in enumerate(_KINDS)}
        self._last = None
        self.counts = {"blank": 0, "drop": 0, "solver": 0}

    # ---- camera ------------------------------------------------------------------------------
    def camera_config(self, base):
        """The FrontCameraConfig the frames are rendered with (the pitch error applied)."""
        if not self.config.pitch_deg:
            return base
        return replace(base, rig=replace(base.rig, pitch_deg=base.rig.pitch_deg + self.config.pitch_deg))

    def frame(self, frame):
        """The frame the planner receives (a CameraFrame with a changed image, the previous frame, or
        None). Masks and geometry are left as rendered: only the image is a sensor reading."""
        c = self.config
        if frame is None:
            return None
        # every generator draws once per step whatever happens, so draws stay aligned across settings
        u_drop = self._rng["drop"].random()
        u_blank = self._rng["blank"].random()
        if c.drop and u_drop < c.drop:
            self.counts["drop"] += 1
            return self._last
        img = frame.image
        if c.blank and u_blank < c.blank:
            self.counts["blank"] += 1
            img = np.zeros_like(img)
        elif c.noise:
            noisy = img.astype(np.float32) + self._rng["noise"].normal(0.0, c.noise, img.shape).astype(np.float32)
            img = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        out = frame if img is frame.image else replace(frame, image=img)
        self._last = out
        return out

    # ---- planner -----------------------------------------------------------------------------
    @property
    def deadline_ms(self) -> float | None:
        return self.config.deadline_ms

    def force_failure(self) -> bool:
        """Draw this step's forced solver failure."""
        if not self.config.solver:
            return False
        hit = bool(self._rng["solver"].random() < self.config.solver)
        self.counts["solver"] += int(hit)
        return hit
