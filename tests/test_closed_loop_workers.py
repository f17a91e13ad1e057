"""closed_loop.workers: a pool's workers end when the process that started them is killed."""
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PARENT = textwrap.dedent("""
    import multiprocessing as mp, os, sys, time
    from concurrent.futures import ProcessPoolExecutor
    from closed_loop.workers import exit_with_parent

    def pid_then_sleep(_):
        time.sleep(0.2)
        return os.getpid()

    def sleep_long(_):
        time.sleep(120)

    if __name__ == "__main__":
        ex = ProcessPoolExecutor(2, mp_context=mp.get_context(sys.argv[1]), initializer=exit_with_parent)
        pids = sorted(set(ex.map(pid_then_sleep, range(6))))
        for _ in range(2):
            ex.submit(sleep_long, 0)
        print(" ".join(map(str, pids)), flush=True)
        time.sleep(120)
""")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (exited, not yet reaped) counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][0] != "Z"
    except FileNotFoundError:
        return False


def _killed_parent_leaves_no_worker(method: str, folder: Path) -> None:
    script = folder / "parent.py"  # a file: spawned workers import the parent's __main__ from it
    script.write_text(PARENT)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, str(script), method], cwd=ROOT, stdout=subprocess.PIPE, text=True, env=env)
    try:
        pids = [int(x) for x in p.stdout.readline().split()]
        assert pids and all(_alive(q) for q in pids)
        os.kill(p.pid, signal.SIGKILL)  # no cleanup of any kind in the parent
        p.wait(10)
        deadline = time.monotonic() + 10.0
        while any(_alive(q) for q in pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(q) for q in pids), f"workers still running: {[q for q in pids if _alive(q)]}"
    finally:
        if p.poll() is None:
            p.kill()


def test_workers_exit_when_the_parent_is_killed_spawn(tmp_path):
    _killed_parent_leaves_no_worker("spawn", tmp_path)  # closed_loop.benchmark's pool


def test_workers_exit_when_the_parent_is_killed_fork(tmp_path):
    _killed_parent_leaves_no_worker("fork", tmp_path)  # closed_loop.collect's pool (the default on Linux)
