"""Opening and closing Zenoh sessions so that a node never hangs.

``zenoh.open`` and ``Session.close`` block in Rust with the GIL released and never look at
signals: a client told to wait for its router (``connect/timeout_ms: -1``) sat in ``open()``
forever, deaf to SIGINT and SIGTERM. So here:

* :func:`open_session` runs ``zenoh.open`` on a helper thread while the main thread waits in
  short, signal-interruptible steps. A client retries one quick attempt at a time (logging
  "still waiting for ..." every few seconds) and gives up after ``--connect-timeout`` seconds
  with :class:`SessionError` (one line, exit status 1). A peer, which Zenoh opens without any
  link, waits the same way for its first link. When the endpoint accepts TCP connections but
  the session is refused twice in a row, it fails at once and says why it probably was
  (missing or wrong user/password, TLS): Zenoh's own error says only "Unable to connect".
* :func:`close_with_deadline` closes on a helper thread and stops waiting after a deadline.
* :func:`install_stop_deadline` (the ``lmsim`` command only): once SIGINT, SIGTERM or SIGHUP
  arrived, the process is gone within the returned :class:`StopDeadline`'s ``seconds``
  (:data:`STOP_DEADLINE_S`, or the command's ``Tool.stop_deadline``) whatever the main thread is
  stuck in (a blocking put, a close, a callback). It watches the signal wakeup fd from a
  thread, so it works even when the main thread cannot run Python.
* :func:`exit_process` ends the process with ``os._exit`` after joining threads and running
  atexit handlers, within a deadline: interpreter teardown with Zenoh objects alive can hang.
"""

from __future__ import annotations

import atexit
import ipaddress
import json
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, NoReturn

import zenoh

from lmsim_zenoh.runtime.endpoints import endpoint_list, tcp_address

DEFAULT_CONNECT_TIMEOUT = 10.0
STOP_DEADLINE_S = 1.5  # after a stop signal; lmsim demo asks for more (its children need up to 5 s)
CLOSE_DEADLINE_S = 1.0
EXIT_DEADLINE_S = 1.5  # joining threads and atexit handlers in exit_process
WAIT_LOG_EVERY_S = 3.0
RETRY_EVERY_S = 0.5

_STOP_SIGNALS = {int(signal.SIGINT), int(signal.SIGTERM)} | (
    {int(signal.SIGHUP)} if hasattr(signal, "SIGHUP") else set())


class SessionError(Exception):
    """The router is unreachable or refused us: reported as one line, exit status 1."""


# -- opening

def open_session(conf: zenoh.Config, connect_timeout: float = DEFAULT_CONNECT_TIMEOUT,
                 log: logging.Logger | None = None, fail_if_refused: bool = False) -> zenoh.Session:
    """Open a session within ``connect_timeout`` seconds (``inf``: wait for ever, ``0``: one try).

    Raises :class:`SessionError` when no endpoint to connect to could be reached in time or the
    session was refused; other Zenoh errors (a bad config, a busy listen port) propagate as they
    are. KeyboardInterrupt and signal exceptions raised while waiting propagate at once; a session
    that opens after we stopped waiting is closed by its helper thread. ``fail_if_refused`` (a one-shot
    tool): when every endpoint is on this machine and nothing listens there, fail at once (the connection
    was refused: no router is coming up in the next second for a command that asks once).
    """
    log = log or logging.getLogger("lmsim.session")
    _check_files(conf)
    mode = _get(conf, "mode") or "peer"
    endpoints = endpoint_list(_get(conf, "connect/endpoints"), mode)
    t0 = time.monotonic()
    wait = _WaitLog(log, endpoints, connect_timeout, t0)
    if mode == "router" or not endpoints:
        session = _open_once(conf, None)
        log.debug("Zenoh session open (%s)", mode)
        return session
    if fail_if_refused and all(_refused(ep) for ep in endpoints):
        raise SessionError(f"cannot reach a Zenoh router at {', '.join(endpoints)}: connection refused (nothing "
                           "listens there: start `lmsim demo` or `lmsim router`, or --connect to another one)")
    attempt = _Attempt(conf, endpoints, connect_timeout, t0, wait)
    session = attempt.client() if mode == "client" else attempt.peer(log)
    wait.done(mode)
    return session


class _Attempt:
    """Opening a session that connects to ``endpoints`` until ``t0 + timeout``, as a client or as a peer."""

    def __init__(self, conf: zenoh.Config, endpoints: list[str], timeout: float, t0: float, wait: _WaitLog) -> None:
        self.conf, self.endpoints, self.timeout, self.t0, self.wait = conf, endpoints, timeout, t0, wait
        self.deadline = t0 + timeout

    def failed(self) -> SessionError:
        return SessionError(_failure_msg(self.endpoints, self.timeout, self.conf))

    def client(self) -> zenoh.Session:
        """One quick attempt at a time: we retry, log and give up ourselves."""
        conf = self.conf
        conf.insert_json5("connect/timeout_ms", "0")
        conf.insert_json5("connect/exit_on_failure", "true")
        refused = 0
        while True:
            try:
                return _open_once(conf, max(self.deadline, self.t0 + 0.5))  # --connect-timeout 0: one try
            except _OpenTimeout:
                raise self.failed() from None
            except Exception as e:
                if not _is_connect_error(e):
                    raise
            listening = [ep for ep in self.endpoints if _listens(ep)]
            refused = refused + 1 if listening else 0
            if refused >= 2:  # up, reachable, and it said no twice: retrying will not help
                raise SessionError(_refused_msg(listening[0], conf))
            if refused == 1:
                continue  # the router may have come up between our attempt and the probe
            if time.monotonic() >= self.deadline:
                raise self.failed()
            self.wait.tick("nothing listens there")
            _sleep_until(min(self.deadline, time.monotonic() + RETRY_EVERY_S))

    def peer(self, log: logging.Logger) -> zenoh.Session:
        """Zenoh opens a peer without any link and keeps trying in the background: wait for its first link."""
        try:
            session = _open_once(self.conf, max(self.deadline, time.monotonic() + 5.0))
        except _OpenTimeout:
            raise self.failed() from None
        try:
            self._until_linked(session)
        except BaseException:
            close_with_deadline(session.close, log)
            raise
        return session

    def _until_linked(self, session: zenoh.Session) -> None:
        # Zenoh retries at most connect/retry/period_max_ms apart: an endpoint that listened all that time and
        # still has no link with us refused us.
        retry_max = (_get(self.conf, "connect/retry/period_max_ms") or 4000) / 1000.0
        listening_since: float | None = None
        next_probe = 0.0
        while not _linked(session):
            now = time.monotonic()
            if now >= next_probe:
                listening = [ep for ep in self.endpoints if _listens(ep)]
                listening_since = (listening_since or now) if listening else None
                next_probe = now + 1.0
                if listening_since is not None and now - listening_since > retry_max + 1.0:
                    raise SessionError(_refused_msg(listening[0], self.conf))
            if now >= self.deadline:
                raise self.failed()
            self.wait.tick("it accepts connections, not our session yet" if listening_since
                           else "nothing listens there")
            _sleep_until(min(self.deadline, time.monotonic() + 0.1))


class _OpenTimeout(Exception):
    pass


_FILE_KEYS = ("transport/auth/usrpwd/dictionary_file",) + tuple(
    f"transport/link/tls/{k}" for k in ("root_ca_certificate", "listen_certificate", "listen_private_key",
                                        "connect_certificate", "connect_private_key"))


def _check_files(conf: zenoh.Config) -> None:
    """A missing key or certificate file named in the config, said plainly (Zenoh's error does not
    name the file, and these paths are relative to the working directory, not to the config file)."""
    for key in _FILE_KEYS:
        path = _get(conf, key)
        if isinstance(path, str) and path and not os.path.isfile(path):
            where = "" if os.path.isabs(path) else f" (relative to the working directory {os.getcwd()})"
            raise ValueError(f"{key}: no such file: {path}{where}")


def _open_once(conf: zenoh.Config, deadline: float | None) -> zenoh.Session:
    """``zenoh.open(conf)`` on a helper thread; the caller waits interruptibly until ``deadline``."""
    opening = _Opening(conf)
    try:
        while not opening.done.wait(0.1 if deadline is None else max(0.0, min(0.1, deadline - time.monotonic()))):
            if deadline is not None and time.monotonic() >= deadline:
                raise _OpenTimeout()
    except BaseException:
        opening.abandon()
        raise
    if opening.error is not None:
        raise opening.error
    return opening.session


class _Opening:
    """``zenoh.open(conf)`` running on its own thread; a session that opens after its waiter left is closed."""

    def __init__(self, conf: zenoh.Config) -> None:
        self._lock = threading.Lock()
        self._abandoned = False
        self.done = threading.Event()
        self.session: zenoh.Session | None = None
        self.error: BaseException | None = None
        threading.Thread(target=self._open, args=(conf,), name="zenoh-open", daemon=True).start()

    def _open(self, conf: zenoh.Config) -> None:
        try:
            s, err = zenoh.open(conf), None
        except BaseException as e:
            s, err = None, e
        with self._lock:
            if self._abandoned:
                if s is not None:
                    _quiet_close(s)
                return
            self.session, self.error = s, err
            self.done.set()

    def abandon(self) -> None:
        """The waiter leaves: close the session if it opened, else have the thread close it when it does."""
        with self._lock:
            if self.done.is_set():
                if self.session is not None:
                    _quiet_close(self.session)
            else:
                self._abandoned = True


def _quiet_close(s: zenoh.Session) -> None:
    try:
        s.close()
    except Exception:
        pass


def _sleep_until(t: float) -> None:
    while True:  # time.sleep is interrupted by signals: their handlers run, and may raise
        left = t - time.monotonic()
        if left <= 0:
            return
        time.sleep(min(left, 0.1))


def _linked(s: zenoh.Session) -> bool:
    info = s.info
    return bool(list(info.routers_zid()) or list(info.peers_zid()))


def _is_connect_error(e: BaseException) -> bool:
    return "Unable to connect" in str(e)


class _WaitLog:
    def __init__(self, log: logging.Logger, endpoints: list[str], timeout: float, t0: float) -> None:
        self.log, self.eps, self.timeout, self.t0, self.next = log, ", ".join(endpoints), timeout, t0, t0

    def tick(self, why: str) -> None:
        now = time.monotonic()
        if now < self.next:
            return
        limit = "no time limit" if math.isinf(self.timeout) else f"giving up after {self.timeout:g} s"
        if self.next == self.t0:
            self.log.warning("waiting for %s: %s (%s; --connect-timeout)", self.eps, why, limit)
        else:
            self.log.warning("still waiting for %s: %s (%.0f s, %s)", self.eps, why, now - self.t0, limit)
        self.next = now + WAIT_LOG_EVERY_S

    def done(self, mode: str) -> None:
        waited = time.monotonic() - self.t0
        if self.next != self.t0:  # we said we were waiting: say it is over
            self.log.info("connected to %s after %.1f s", self.eps, waited)
        else:
            self.log.debug("Zenoh session open (%s) to %s in %.2f s", mode, self.eps, waited)


# -- what went wrong

def _get(conf: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(conf.get_json(key))
    except Exception:
        return None


def _listens(ep: str) -> bool:
    """True when ``ep`` accepts a TCP connection (for tcp/, tls/ and ws/ endpoints)."""
    hp = tcp_address(ep)
    if hp is None:
        return False
    try:
        with socket.create_connection(hp, timeout=1.0):
            return True
    except OSError:
        return False


def _refused(ep: str) -> bool:
    """True when ``ep`` is a TCP endpoint on this machine that refuses connections (nothing listens)."""
    hp = tcp_address(ep)
    if hp is None:
        return False
    try:
        if not ipaddress.ip_address(socket.gethostbyname(hp[0]) if ":" not in hp[0] else hp[0]).is_loopback:
            return False  # another machine: it may be slow or come up; keep --connect-timeout
        with socket.create_connection(hp, timeout=0.5):
            return False
    except ConnectionRefusedError:
        return True
    except (OSError, ValueError):
        return False


def _failure_msg(endpoints: list[str], timeout: float, conf: zenoh.Config) -> str:
    """Why no session opened in time: refused when an endpoint listens, else unreachable."""
    listening = [ep for ep in endpoints if _listens(ep)]
    if listening:
        return _refused_msg(listening[0], conf)
    eps = ", ".join(endpoints)
    why = ("nothing accepts connections there" if any(tcp_address(ep) for ep in endpoints)
           else "no link could be established")
    return f"cannot reach a Zenoh router at {eps}: {why} (gave up after {timeout:g} s; see --connect-timeout)"


def _refused_msg(ep: str, conf: zenoh.Config) -> str:
    user = _get(conf, "transport/auth/usrpwd/user")
    tls = ep.startswith("tls/")
    if user:
        why = (f"refused the session of user {user!r}: probably a wrong user name or password "
               "(transport/auth/usrpwd in the --zenoh-config file)"
               + (", or a TLS certificate problem (root_ca_certificate, the certificate's host name)" if tls
                  else ", or it speaks TLS there (connect to tls/...)"))
    elif tls:
        why = ("refused the session: a TLS certificate problem (root_ca_certificate, the certificate's "
               "host name), or the router requires a user and password (transport/auth/usrpwd)")
    else:
        why = ("refused the session: it probably requires a user and password (give --zenoh-config with "
               "transport/auth/usrpwd user and password), or it speaks TLS (connect to tls/...)")
    return f"the Zenoh router at {ep} {why}"


# -- closing and stopping

def close_with_deadline(close: Callable[[], None], log: logging.Logger | None = None,
                        deadline: float = CLOSE_DEADLINE_S) -> bool:
    """Run ``close()`` on a helper thread; True when it finished within ``deadline`` seconds."""
    done = threading.Event()

    def run() -> None:
        try:
            close()
        except Exception as e:
            (log or logging.getLogger("lmsim.session")).warning("closing the Zenoh session: %s", e)
        finally:
            done.set()

    threading.Thread(target=run, name="zenoh-close", daemon=True).start()
    end = time.monotonic() + deadline
    while not done.wait(max(0.0, min(0.1, end - time.monotonic()))):
        if time.monotonic() >= end:
            (log or logging.getLogger("lmsim.session")).warning(
                "closing the Zenoh session takes more than %.1f s; leaving it", deadline)
            return False
    return True


class StopDeadline:
    """The deadline of a process's stop: ``seconds`` after the first stop signal it exits, whatever it is
    doing. Holds the signal wakeup socket pair, which must live as long as the process."""

    def __init__(self, seconds: float, r: socket.socket, w: socket.socket) -> None:
        self.seconds = seconds  # may be changed until the signal comes (the command asks for its own)
        self._r, self._w = r, w

    def watch(self) -> None:
        while True:
            try:
                data = self._r.recv(64)
            except OSError:
                return
            if not data:
                return
            if any(b in _STOP_SIGNALS for b in data):
                break
        seconds = self.seconds
        time.sleep(seconds)
        _force_exit(0, f"still stopping {seconds:g} s after the signal; exiting now")


def install_stop_deadline(seconds: float = STOP_DEADLINE_S) -> StopDeadline | None:
    """After SIGINT, SIGTERM or SIGHUP, ``os._exit(0)`` once the returned deadline's ``seconds`` have passed
    (None: not the main thread, or the wakeup fd cannot be set).

    Call once, from the main thread of a command-line process (not a test runner: it ends the process).
    Python's C-level signal handler writes each signal number to the wakeup fd whichever thread
    received it and whatever the main thread is blocked in; a daemon thread reads it.
    """
    if threading.current_thread() is not threading.main_thread():
        return None
    r, w = socket.socketpair()
    w.setblocking(False)
    try:
        signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
    except (ValueError, OSError):
        r.close()
        w.close()
        return None
    deadline = StopDeadline(seconds, r, w)
    threading.Thread(target=deadline.watch, name="lmsim-stop-deadline", daemon=True).start()
    return deadline


def _force_exit(code: int, why: str) -> NoReturn:
    name = os.path.basename(sys.argv[0]) if sys.argv else "lmsim"
    try:  # os.write: a logging or stream lock may be held by the stuck thread
        os.write(2, f"{time.strftime('%H:%M:%S')} WARNING lmsim ({name} {os.getpid()}): {why}\n".encode())
    except OSError:
        pass
    os._exit(code)


def exit_process(code: int) -> NoReturn:
    """End the process with ``code``: join threads, run atexit handlers, flush, ``os._exit``.

    Skips the interpreter teardown (which can hang with Zenoh objects or threads alive); all
    within :data:`EXIT_DEADLINE_S`, after which the process exits anyway.
    """
    def backstop() -> None:
        time.sleep(EXIT_DEADLINE_S)
        _force_exit(code, f"threads or atexit handlers still busy {EXIT_DEADLINE_S:g} s after the end; exiting now")

    threading.Thread(target=backstop, name="lmsim-exit-deadline", daemon=True).start()
    me = threading.current_thread()
    for t in threading.enumerate():
        if t is not me and not t.daemon:
            t.join()
    try:
        atexit._run_exitfuncs()
    except BaseException:
        pass
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # a closed pipe (``lmsim echo ... | head``)
            pass
    os._exit(code)
