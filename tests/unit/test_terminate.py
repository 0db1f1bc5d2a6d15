"""rws.live.terminate: children that stop on SIGTERM exit with it; one that ignores it is killed at the timeout."""
import signal
import subprocess
import sys

from rws.live import terminate

WAITS = "import time\nprint('ready', flush=True)\ntime.sleep(60)"
IGNORES = "import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\nprint('ready', flush=True)\ntime.sleep(60)"


def _start(code: str) -> subprocess.Popen:
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"      # its signal handling is in place
    return child


def test_terminate_stops_each_child_and_kills_one_that_ignores_sigterm():
    polite, stubborn, done = _start(WAITS), _start(IGNORES), _start("print('ready', flush=True)")
    done.wait()
    terminate([polite, stubborn, done], timeout=1.0)
    assert polite.returncode == -signal.SIGTERM
    assert stubborn.returncode == -signal.SIGKILL
    assert done.returncode == 0
    for child in (polite, stubborn, done):
        child.stdout.close()
