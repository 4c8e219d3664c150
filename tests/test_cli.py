"""occjax.cli: a child started with $OCCJAX_END_WITH_PID ends when its parent is killed."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# the parent starts one child that arms end_with_parent and then sleeps; it prints the child's
# pid and waits to be killed
PARENT = textwrap.dedent("""
    import os, subprocess, sys, time
    env = dict(os.environ, OCCJAX_END_WITH_PID=str(os.getpid()))
    child = subprocess.Popen([sys.executable, "-c", (
        "import time\\n"
        "from occjax import cli\\n"
        "cli.end_with_parent()\\n"
        "import os\\n"
        "assert 'OCCJAX_END_WITH_PID' not in os.environ\\n"
        "print('armed', flush=True)\\n"
        "time.sleep(60)\\n")], env=env, stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "armed"
    print(child.pid, flush=True)
    time.sleep(60)
""")


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"  # a zombie has ended
    except FileNotFoundError:
        return False


def _ignore_sigint():
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="prctl(PR_SET_PDEATHSIG)")
@pytest.mark.parametrize("sigint", ["default", "ignored"])
def test_a_child_ends_when_its_parent_is_killed(sigint):
    """Also where the parent was started with SIGINT ignored (a background job: nohup, `cmd &`
    in a script), which the child inherits: the parent-death SIGINT must still end it."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    # from the test's own state to a known one: default handling, or ignored as in a
    # background job (restore_signals leaves an ignored SIGINT ignored in the new process)
    pre = _ignore_sigint if sigint == "ignored" else (
        lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    parent = subprocess.Popen([sys.executable, "-c", PARENT], stdout=subprocess.PIPE, text=True,
                              env=env, preexec_fn=pre)
    try:
        child = int(parent.stdout.readline())
        assert _alive(child)
        parent.send_signal(signal.SIGKILL)
        parent.wait(10)
        deadline = time.monotonic() + 20
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(child), "the child outlived its killed parent"
    finally:
        parent.kill()


def test_without_the_variable_nothing_is_armed(monkeypatch):
    from occjax import cli

    monkeypatch.delenv(cli.END_WITH_PARENT, raising=False)
    cli.end_with_parent()
    if sys.platform.startswith("linux"):
        import ctypes

        signo = ctypes.c_int(-1)
        assert ctypes.CDLL(None).prctl(2, ctypes.byref(signo), 0, 0, 0) == 0  # PR_GET_PDEATHSIG
        assert signo.value == 0  # no parent-death signal armed in this process


def test_a_ctrl_c_while_a_tool_imports_is_the_one_interrupt_line():
    """As `python -m occjax.<tool>` locates its module (sys.argv[0] == '-m'), importing occjax
    arms the handler; a SIGINT before the tool's main starts ends with exit 130 and the line."""
    code = ("import sys; sys.argv = ['-m']\n"
            "import occjax, os, signal, time\n"
            "os.kill(os.getpid(), signal.SIGINT)\n"
            "time.sleep(30)\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=120)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip() == "interrupted; run the same command to resume"


def test_a_plain_import_of_occjax_leaves_ctrl_c_alone():
    # the handler Python started with (default_int_handler, or SIG_IGN where the test runs in
    # a background job) is the one after the import
    code = ("import signal\n"
            "before = signal.getsignal(signal.SIGINT)\n"
            "import occjax\n"
            "assert signal.getsignal(signal.SIGINT) is before\n")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
