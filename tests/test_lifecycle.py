"""Processes stop cleanly on SIGINT/SIGTERM, however the signals arrive (swarmlink.lifecycle)."""

import subprocess
import sys
import textwrap

import pytest

# The handler of the first SIGTERM lands while the main thread holds the stop event's lock
# (where a nested handler hung the simulator for good), and a second SIGTERM follows.
SCRIPT = textwrap.dedent("""
    import os, signal, threading, time
    from swarmlink.lifecycle import stop_on_signals
    stop = threading.Event()
    stop_on_signals(stop)
    with stop._cond:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.2)  # the handler runs here, inside the lock
    os.kill(os.getpid(), signal.SIGTERM)  # ignored now
    assert stop.wait(5.0), "stop was never set"
    print("stopped")
""")


def test_a_signal_landing_inside_the_stop_event_s_lock_still_stops_the_process():
    proc = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0 and proc.stdout.strip() == "stopped", proc.stderr[-2000:]


@pytest.mark.integration
def test_a_lockstep_simulator_waiting_for_its_agents_stops_on_sigterm(port, fleet):
    """Before this, a lockstep world without its agents waited out the whole startup
    timeout (180 s) whatever it was told."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarm", "sim", "circle-swap", "-p", "robots=2", "-p", "radius=2", "--lockstep",
         "--listen", f"tcp/127.0.0.1:{port}", "--no-multicast", "--fleet", fleet],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        import time

        time.sleep(8.0)  # up and waiting for agents that never come
        assert proc.poll() is None
        proc.terminate()
        proc.terminate()
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
