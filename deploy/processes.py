"""Child processes started, watched and stopped together.

Every orchestrator (the local fleet of ``swarm launch``/``swarm eval``, the network
namespace lab, the fault-matrix cells) starts its children through :class:`ProcessGroup`:

- each child runs in a session of its own, so Ctrl-C reaches only the orchestrator (which
  stops the children in order) and a signal to the child's process group reaches whatever
  it started too;
- each child gets SIGTERM when the orchestrator dies (``PR_SET_PDEATHSIG``), so a crash
  leaves no orphans;
- closing sends SIGTERM to every running group, SIGKILL to what is left after
  ``stop_timeout_s``, and reaps every child;
- a child started with a :class:`RestartPolicy` is supervised: when it crashes it is
  started again after a delay, within a start limit, as systemd's ``Restart=on-failure``
  does for the shipped units (the launcher's agents; see ``deploy/systemd``).
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

log = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1
POLL_S = 0.2  # how often a wait checks the children
STOP_TIMEOUT_S = 5.0
KILL_TIMEOUT_S = 5.0  # wall time for a SIGKILLed child to be reaped


def _die_with_parent() -> None:  # runs in the child between fork and exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


# Signals after which systemd's Restart=on-failure counts an exit as clean (no restart).
CLEAN_SIGNALS = (signal.SIGHUP, signal.SIGINT, signal.SIGTERM, signal.SIGPIPE)


@dataclass(frozen=True)
class RestartPolicy:
    """When a supervised child that ended is started again: systemd's
    ``Restart=on-failure`` with ``RestartSec=delay_s``, ``StartLimitIntervalSec=interval_s``,
    ``StartLimitBurst=burst`` and ``RestartPreventExitStatus=prevent_exit_status``, the
    values of ``deploy/systemd/swarm-agent@.service`` (a test compares them).

    A child that exits non-zero, or is killed by a signal other than SIGHUP, SIGINT,
    SIGTERM and SIGPIPE, is restarted ``delay_s`` wall seconds after it ended, unless its
    exit status is in ``prevent_exit_status`` (2: a configuration error, which a restart
    does not fix). At most ``burst`` starts, the first one included, fall within any
    ``interval_s`` wall seconds: a start beyond that is refused and the child is given up.
    """

    delay_s: float = 2.0
    interval_s: float = 60.0
    burst: int = 10
    prevent_exit_status: tuple[int, ...] = (2,)

    def __post_init__(self) -> None:
        if self.delay_s < 0 or self.interval_s < 0 or self.burst < 1:
            raise ValueError(f"a restart policy needs delay_s, interval_s >= 0 and burst >= 1, got {self}")

    def restarts_after(self, returncode: int) -> bool:
        """Whether an exit with ``returncode`` (negative: killed by that signal) is a failure
        to restart after."""
        if returncode == 0 or returncode in self.prevent_exit_status:
            return False
        return returncode > 0 or -returncode not in CLEAN_SIGNALS

    def allows_start(self, starts: Sequence[float], now: float) -> bool:
        """Whether one more start at ``now`` stays within the start limit, given the times
        of the earlier ``starts`` (s, one clock)."""
        return sum(now - t < self.interval_s for t in starts) < self.burst


@dataclass(frozen=True)
class SupervisionEvent:
    """What the supervision did to child ``name``: ``kind`` is ``crashed`` (it will be
    restarted), ``restarted``, ``given up`` (crashed past the start limit, or with an exit
    status that is not restarted) or ``exited`` (ended cleanly; not restarted).
    ``returncode``: how it ended (None for ``restarted``); ``restarts``: its restarts so far."""

    name: str
    kind: str
    returncode: int | None
    restarts: int


@dataclass(frozen=True)
class ChildRestarts:
    """A supervised child's record: ``restarts`` so far, and whether it was given up."""

    restarts: int = 0
    given_up: bool = False


@dataclass(frozen=True)
class _Launch:
    """How a child was started, to start it again the same way."""

    argv: tuple[str, ...]
    log_file: Path | None
    env: Mapping[str, str] | None
    cwd: Path | None


@dataclass
class _Supervised:
    launch: _Launch
    policy: RestartPolicy
    starts: list[float] = field(default_factory=list)  # wall clock, s
    restarts: int = 0
    ended_at: float | None = None  # when its current end was noticed (restart pending)
    done: bool = False  # never started again: given up, ended cleanly, or the group closed
    given_up: bool = False


class ProcessFailed(RuntimeError):
    """A child exited with an error (``returncode`` non-zero)."""

    def __init__(self, name: str, returncode: int) -> None:
        super().__init__(f"process {name} exited with code {returncode}")
        self.name = name
        self.returncode = returncode


class ProcessTimeout(RuntimeError):
    """An awaited child was still running at the deadline."""

    def __init__(self, name: str, timeout_s: float) -> None:
        super().__init__(f"process {name} did not end within {timeout_s:.0f} s of wall time")
        self.name = name
        self.timeout_s = timeout_s


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)  # the child leads its own session, so its pgid is its pid
    except (ProcessLookupError, PermissionError):
        pass


class ProcessGroup:
    """Named child processes; a context manager (closing stops and reaps them all).

    ``procs[name]``: the child started last under ``name`` (a name can be reused once its
    process has ended, e.g. to restart a killed agent). ``stop_timeout_s``: wall time
    between SIGTERM and SIGKILL on close (s). ``on_event``: called with every
    :class:`SupervisionEvent` (on the thread that runs :meth:`supervise`). Thread-safe:
    a child may be signalled from another thread while the group supervises.
    """

    def __init__(self, stop_timeout_s: float = STOP_TIMEOUT_S,
                 on_event: Callable[[SupervisionEvent], None] | None = None) -> None:
        self.stop_timeout_s = stop_timeout_s
        self.procs: dict[str, subprocess.Popen] = {}
        self._supervised: dict[str, _Supervised] = {}
        self._on_event = on_event
        self._lock = threading.RLock()

    def __enter__(self) -> "ProcessGroup":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def start(self, name: str, argv: Sequence[str], *, log_file: Path | None = None,
              env: Mapping[str, str] | None = None, cwd: Path | None = None,
              wrapper: Sequence[str] = (), restart: RestartPolicy | None = None) -> subprocess.Popen:
        """Start ``[*wrapper, *argv]`` as ``name``, stdout and stderr to ``log_file`` (None:
        discarded). ``env``: added to this process's environment. ``wrapper``: a prefix that
        runs ``argv`` elsewhere, e.g. ``ip netns exec NS``. ``restart``: supervise it, see
        :meth:`supervise` (None: a crash is reported by :meth:`wait_for_exit`)."""
        launch = _Launch(tuple([*wrapper, *argv]), log_file, env, cwd)
        with self._lock:
            if name in self.procs and self.procs[name].poll() is None:
                raise ValueError(f"process {name} is already running")
            proc = self._spawn(name, launch, append=False)
            if restart is not None:
                self._supervised[name] = _Supervised(launch, restart, starts=[time.monotonic()])
            else:
                self._supervised.pop(name, None)
        return proc

    def _spawn(self, name: str, launch: _Launch, append: bool) -> subprocess.Popen:
        if launch.log_file is not None:
            launch.log_file.parent.mkdir(parents=True, exist_ok=True)
            out = open(launch.log_file, "a" if append else "w")
            if append:  # a restart keeps the log of the run that crashed above it
                out.write(f"--- {name} restarted by its supervisor ---\n")
                out.flush()
        else:
            out = subprocess.DEVNULL
        try:
            proc = subprocess.Popen(
                list(launch.argv), stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, cwd=launch.cwd,
                env=dict(os.environ, PYTHONUNBUFFERED="1", **(launch.env or {})),
                preexec_fn=_die_with_parent, start_new_session=True,
            )
        finally:
            if launch.log_file is not None:
                out.close()  # the child holds its own descriptor
        self.procs[name] = proc
        log.debug("started %s (pid %d)", name, proc.pid)
        return proc

    def is_running(self, name: str) -> bool:
        return self.procs[name].poll() is None

    def rss_mb(self) -> dict[str, float]:
        """Resident memory (MB) of each running child, by name (Linux ``/proc``)."""
        with self._lock:
            running = {name: p.pid for name, p in self.procs.items() if p.poll() is None}
        out = {}
        for name, pid in running.items():
            try:
                with open(f"/proc/{pid}/status") as f:
                    line = next(x for x in f if x.startswith("VmRSS:"))
                out[name] = int(line.split()[1]) / 1024.0
            except (OSError, StopIteration, ValueError):  # it ended meanwhile
                continue
        return out

    def crashed(self, ignore: Sequence[str] = ()) -> list[str]:
        """Names of the unsupervised children (but those in ``ignore``) that exited with an
        error; a supervised child's crash is :meth:`supervise`'s to handle."""
        with self._lock:
            return [name for name, p in self.procs.items()
                    if name not in ignore and name not in self._supervised and p.poll() not in (None, 0)]

    def restart_record(self, name: str) -> ChildRestarts:
        """How often supervised child ``name`` was restarted, and whether it was given up."""
        with self._lock:
            s = self._supervised.get(name)
            return ChildRestarts() if s is None else ChildRestarts(s.restarts, s.given_up)

    def supervise(self) -> list[SupervisionEvent]:
        """Restart the supervised children whose :class:`RestartPolicy` says so and whose
        delay has passed; give up those past their start limit. Call it often (every
        :meth:`wait_for_exit` poll does). Returns (and logs, and passes to ``on_event``)
        what it did."""
        events: list[SupervisionEvent] = []
        now = time.monotonic()
        with self._lock:
            for name, s in self._supervised.items():
                code = self.procs[name].poll()
                if code is None or s.done:
                    continue
                if s.ended_at is None:
                    s.ended_at = now
                    events.append(self._ended(name, s, code))
                elif now - s.ended_at >= s.policy.delay_s:
                    events.append(self._restart(name, s, code, now))
        for event in events:
            if self._on_event is not None:
                self._on_event(event)
        return events

    def _ended(self, name: str, s: _Supervised, code: int) -> SupervisionEvent:
        if not s.policy.restarts_after(code):
            s.done = True
            if code == 0 or -code in CLEAN_SIGNALS:
                log.info("process %s ended (%s); not restarted", name, describe_exit(code))
                return SupervisionEvent(name, "exited", code, s.restarts)
            s.given_up = True
            log.error("process %s failed (%s): not restarted (RestartPreventExitStatus)", name, describe_exit(code))
            return SupervisionEvent(name, "given up", code, s.restarts)
        log.warning("process %s crashed (%s); restarting in %.1f s", name, describe_exit(code), s.policy.delay_s)
        return SupervisionEvent(name, "crashed", code, s.restarts)

    def _restart(self, name: str, s: _Supervised, code: int, now: float) -> SupervisionEvent:
        if not s.policy.allows_start(s.starts, now):
            s.done = s.given_up = True
            log.error("process %s crashed %d times within %.0f s (start limit %d): given up", name,
                      s.restarts + 1, s.policy.interval_s, s.policy.burst)
            return SupervisionEvent(name, "given up", code, s.restarts)
        s.starts.append(now)
        s.restarts += 1
        s.ended_at = None
        proc = self._spawn(name, s.launch, append=True)
        log.warning("process %s restarted (restart %d, pid %d)", name, s.restarts, proc.pid)
        return SupervisionEvent(name, "restarted", None, s.restarts)

    def send_signal(self, name: str, sig: int = signal.SIGKILL) -> bool:
        """Send ``sig`` to ``name``'s process group without waiting; False when it was not
        running."""
        with self._lock:
            proc = self.procs.get(name)
            if proc is None or proc.poll() is not None:
                return False
            _signal_group(proc, sig)
            return True

    def kill(self, name: str, sig: int = signal.SIGKILL, timeout_s: float = 10.0) -> int:
        """Send ``sig`` to ``name``'s process group and wait up to ``timeout_s`` for it to end;
        its exit code."""
        self.send_signal(name, sig)
        return self.procs[name].wait(timeout_s)

    def wait_for_exit(self, name: str, timeout_s: float | None = None, *, stop: threading.Event | None = None,
                      poll_s: float = POLL_S, on_poll: Callable[[], None] | None = None) -> int | None:
        """Wait for ``name`` to end; its exit code, or None when ``stop`` was set first.

        Supervises the other children meanwhile (:meth:`supervise`, every ``poll_s``).
        Raises :class:`ProcessFailed` as soon as an unsupervised child exits with an error,
        and :class:`ProcessTimeout` when ``name`` still runs after ``timeout_s`` (None: no
        limit). ``on_poll`` runs every ``poll_s`` seconds while waiting (e.g. a status line).
        """
        proc = self.procs[name]
        stop = stop or threading.Event()
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while proc.poll() is None and not stop.is_set():
            self.supervise()
            crashed = self.crashed(ignore=(name,))
            if crashed:
                raise ProcessFailed(crashed[0], self.procs[crashed[0]].returncode)
            if deadline is not None and time.monotonic() > deadline:
                raise ProcessTimeout(name, timeout_s)
            if on_poll is not None:
                on_poll()
            stop.wait(poll_s)
        return proc.returncode

    def close(self) -> None:
        """SIGTERM every running child's process group, SIGKILL what is left after
        ``stop_timeout_s``; reap all. Safe to call again."""
        with self._lock:
            for s in self._supervised.values():
                s.done = True  # what close stops stays stopped
            running = [p for p in self.procs.values() if p.poll() is None]
        for proc in running:
            _signal_group(proc, signal.SIGTERM)
        deadline = time.monotonic() + self.stop_timeout_s
        for proc in running:
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _signal_group(proc, signal.SIGKILL)
                try:
                    proc.wait(KILL_TIMEOUT_S)
                except subprocess.TimeoutExpired:  # stuck in the kernel: report, reap the rest
                    log.warning("process %d did not end after SIGKILL", proc.pid)


def describe_exit(returncode: int) -> str:
    """``exit code 3`` or ``killed by SIGKILL`` for a Popen returncode."""
    if returncode >= 0:
        return f"exit code {returncode}"
    try:
        return f"killed by {signal.Signals(-returncode).name}"
    except ValueError:
        return f"killed by signal {-returncode}"
