"""The versions of the libraries a result depends on, recorded in every results file.

Closed-loop trajectories are deterministic for one set of versions and change with them (a
library's last-bit numerics flip marginal decisions, and one flip changes the rest of an
episode), so a figure is reproducible only together with these; `constraints.txt` pins them for
`make setup`."""
from __future__ import annotations

import platform
from importlib import metadata

PACKAGES = ("numpy", "scipy", "torch", "opencv-python-headless", "shapely", "osqp", "casadi", "numba",
            "highway-env", "gymnasium", "pygame-ce")


def library_versions() -> dict[str, str]:
    """{package: version} for the packages results depend on (and Python); "missing" for one not
    installed."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out
