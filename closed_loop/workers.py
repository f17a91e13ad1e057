"""Worker processes that end with the process that started them.

`closed_loop.benchmark` and `closed_loop.collect` run episodes in a `ProcessPoolExecutor`. When the
parent is killed (SIGKILL, a session ending, an out-of-memory kill) its workers are not told: they
used to run on, each at a full core, finishing episodes nobody collects and slowing every later
timing on the machine. `exit_with_parent` (a pool's initializer) makes each worker watch its parent
and exit once it is gone."""
from __future__ import annotations

import os
import threading
import time


def exit_with_parent(poll_s: float = 0.5) -> None:
    """In a worker process: exit (status 1, no cleanup) as soon as the process that started it is
    gone, i.e. this process has been handed to another parent. Polls every poll_s seconds in a
    daemon thread; returns at once."""
    parent = os.getppid()

    def watch():
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()
