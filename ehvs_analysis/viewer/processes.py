"""The Rerun processes ehvs starts (native viewers, gRPC proxy + web-viewer servers),
the sockets it probes, and their cleanup. No ``import rerun`` here.

Every server this module starts binds ``127.0.0.1`` unless the caller names
another host. The SDK's ``serve_grpc``/``rr.spawn``/``serve_web_viewer`` bind all
interfaces in 0.41, so the viewer and the web-viewer server are started as
``rerun ... --bind HOST`` processes instead (`spawn_viewer`, `start_server`).

Lifetime
--------
Each process is started in a session of its own (``start_new_session``), so a
Ctrl-C in the terminal, a ``kill`` of ehvs or a closed terminal does not reach it:
ehvs stops it itself. Every `RerunProcess` started here is *owned* until it is
`RerunProcess.detach`-ed or stopped:

- when ehvs is ended by SIGINT, SIGTERM or SIGHUP (`ehvs_analysis.interrupt`), the
  process group of every owned process is sent SIGINT at once, and stopped
  (SIGINT, then SIGTERM, then SIGKILL) before ehvs exits;
- at the interpreter's exit, every owned process is stopped the same way.

The one process meant to outlive ehvs is a native viewer spawned by ``simulate
--rerun`` or ``replay --spawn`` whose recording was sent completely: the command
detaches it, so its window stays open for the user (closing the window ends it).
A viewer already listening on the port is reused, never started or stopped, and
the CLI says so on stderr with its address.
"""

from __future__ import annotations

import atexit
import contextlib
import ipaddress
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
from dataclasses import dataclass, field

from .. import interrupt
from ..errors import EhvsError

__all__ = [
    "DEFAULT_GRPC_PORT",
    "DEFAULT_HOST",
    "DEFAULT_WEB_PORT",
    "RerunProcess",
    "ViewerError",
    "check_host",
    "check_port",
    "check_reachable",
    "owned_processes",
    "serve_until_interrupted",
    "spawn_viewer",
    "start_server",
    "stop_owned",
]

DEFAULT_HOST = "127.0.0.1"
"""Bind address of every server unless the user names another."""

DEFAULT_GRPC_PORT = 9876
"""Rerun's default gRPC port (viewer and proxy)."""

DEFAULT_WEB_PORT = 9090
"""Rerun's default web-viewer HTTP port."""

_ANSI = re.compile(r"\x1b\[[0-9;]*m")


class ViewerError(EhvsError):
    """A Rerun viewer or server could not be started or reached (one-line message)."""


@dataclass(eq=False)
class RerunProcess:
    """A ``rerun`` process started by this module (or a viewer found listening).

    Attributes
    ----------
    pid : int
        Its process id (it leads its own process group and session); -1 when reused.
    grpc_url : str
        ``rerun+http://HOST:PORT/proxy``: where SDKs send and native viewers connect.
    web_url : str or None
        Address of the web viewer (servers only), already pointed at `grpc_url`.
    reused : bool
        True when a viewer already listening was reused (ehvs did not start it).
    """

    pid: int
    grpc_url: str
    web_url: str | None
    _popen: subprocess.Popen[bytes] | None
    reused: bool = field(default=False)

    def stop(self, timeout_s: float = 2.0) -> None:
        """End the process group this module started (no-op if it is gone or was reused).

        Ctrl-C first (SIGINT: rerun finishes what it writes), then SIGTERM, then SIGKILL,
        each after ``timeout_s`` seconds without exit.
        """
        _disown(self)
        if self._popen is None or self._popen.poll() is not None:
            return
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.pid, sig)
            try:
                self._popen.wait(timeout=timeout_s)
                return
            except subprocess.TimeoutExpired:
                continue

    def detach(self) -> None:
        """Let the process outlive ehvs (a viewer whose window the user keeps)."""
        _disown(self)

    def wait(self) -> int:
        """Block until the process exits; return its exit status."""
        return self._popen.wait() if self._popen is not None else 0

    @property
    def owned(self) -> bool:
        """Whether ehvs stops it when ehvs ends (see the module docstring)."""
        return self in _OWNED


_OWNED: list[RerunProcess] = []
_OWNED_LOCK = threading.Lock()


def owned_processes() -> list[RerunProcess]:
    """The processes that end when ehvs ends (started here, neither stopped nor detached)."""
    with _OWNED_LOCK:
        return list(_OWNED)


def _own(proc: RerunProcess) -> None:
    with _OWNED_LOCK:
        _OWNED.append(proc)


def _disown(proc: RerunProcess) -> None:
    with _OWNED_LOCK, contextlib.suppress(ValueError):
        _OWNED.remove(proc)


def _signal_owned() -> None:
    """On a signal to ehvs: Ctrl-C to every owned process group at once (no waiting)."""
    for proc in owned_processes():
        if proc._popen is not None and proc._popen.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGINT)


def stop_owned(timeout_s: float = 2.0) -> None:
    """Stop every owned process (`RerunProcess.stop`); run at the interpreter's exit."""
    for proc in owned_processes():
        proc.stop(timeout_s)


interrupt.on_interrupt(_signal_owned)
atexit.register(stop_owned)


def check_host(host: str) -> None:
    """Raise `EhvsError` unless ``host`` is an IP address (a bind address)."""
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise EhvsError(f"host = {host!r} is not an IP address; allowed: an address of this "
                        "machine, e.g. 127.0.0.1 (the default) or 0.0.0.0 (all interfaces)") from None


def check_port(name: str, port: int) -> None:
    """Raise `EhvsError` unless ``port`` is a TCP port number."""
    if not (isinstance(port, int) and not isinstance(port, bool) and 1 <= port <= 65535):
        raise EhvsError(f"{name} = {port!r} is not a TCP port; allowed: 1 to 65535")


def check_reachable(url: str) -> None:
    """Raise `ViewerError` unless something accepts connections at a gRPC URL's host:port."""
    if not url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        raise EhvsError(f"viewer URL {url!r} is not a Rerun gRPC URL; allowed: "
                        "rerun+http://HOST:PORT/proxy")
    parsed = urllib.parse.urlsplit(url.replace("rerun+", "", 1).replace("rerun://", "https://", 1))
    try:
        port = parsed.port or (443 if parsed.scheme == "https" else 80)
    except ValueError:
        raise EhvsError(f"viewer URL {url!r} has a bad port") from None
    host = parsed.hostname or ""
    if not _accepts(host, port):
        raise ViewerError(f"no Rerun viewer accepts connections at {url} (start one with "
                          f"`rerun --bind 127.0.0.1 --port {port}`, or use --rerun to spawn one)")


def _grpc_url(host: str, port: int) -> str:
    return f"rerun+http://{_url_host(host)}:{port}/proxy"


def _url_host(host: str) -> str:
    # Where a client connects: the wildcard addresses mean "this machine" for us.
    if host in ("0.0.0.0", "::", ""):
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


def _accepts(host: str, port: int) -> bool:
    """Whether something accepts TCP connections on host:port (0.1 s probe)."""
    try:
        with socket.create_connection((_url_host(host).strip("[]"), port), timeout=0.1):
            return True
    except OSError:
        return False


def _has_display() -> bool:
    """Whether a native window can open: always on macOS/Windows, else X11 or Wayland."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


_NO_DISPLAY = ("no display to open a native Rerun viewer on (DISPLAY and WAYLAND_DISPLAY are "
               "unset); allowed: --save FILE.rrd (replay) or --rerun-save FILE.rrd (simulate) "
               "to open later, or `ehvs replay ... --serve` for the web viewer")


def _start_rerun(args: list[str], host: str, ports: list[int], url: str, web: str | None,
                 timeout_s: float) -> RerunProcess:
    env = dict(os.environ, RERUN_APP_ONLY="true")  # an app, not a first run: no analytics prompt
    # The viewer's log goes to an unnamed temporary file: read on failure, never a full pipe.
    log = tempfile.TemporaryFile()
    try:
        popen = subprocess.Popen([sys.executable, "-m", "rerun_cli", *args], env=env,
                                 stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                 start_new_session=True)
    except OSError as exc:
        log.close()
        raise ViewerError(f"cannot start the rerun viewer: {exc}") from None
    proc = RerunProcess(pid=popen.pid, grpc_url=url, web_url=web, _popen=popen)
    _own(proc)  # from here on it ends with ehvs, whatever happens
    try:
        deadline = time.monotonic() + timeout_s
        while not all(_accepts(host, p) for p in ports):
            if popen.poll() is not None:
                _disown(proc)
                log.seek(0)
                text = _ANSI.sub("", log.read().decode(errors="replace"))
                if "--headless" not in args and "--serve-web" not in args and (
                        "winit" in text or not _has_display()):
                    raise ViewerError(_NO_DISPLAY)
                last = [ln for ln in text.splitlines() if ln.strip()][-1:] or ["no message"]
                raise ViewerError(f"rerun exited with status {popen.returncode}: "
                                  f"{last[0][-300:]}")
            if time.monotonic() > deadline:
                raise ViewerError(f"rerun did not listen on {host} ports {ports} "
                                  f"within {timeout_s:g} s")
            time.sleep(0.05)
    except BaseException:
        proc.stop()
        raise
    finally:
        log.close()  # the child keeps its own descriptor
    return proc


def spawn_viewer(*, host: str = DEFAULT_HOST, port: int = DEFAULT_GRPC_PORT,
                 headless: bool = False, timeout_s: float = 30.0) -> RerunProcess:
    """Start a native Rerun viewer listening on ``host:port``, or reuse one already there.

    The viewer is owned (it ends with ehvs, see the module docstring) until
    `RerunProcess.detach`-ed; the CLI detaches it once the recording is sent, so the
    window stays open. When something already accepts connections on
    ``host:port`` it is assumed to be a Rerun viewer and reused, as ``rr.spawn``
    does (``reused`` is then True).

    Parameters
    ----------
    host : str
        Bind address of the viewer's gRPC server; 127.0.0.1 (this machine only) by default.
    port : int
        Its port.
    headless : bool
        No window (for tests and screenshots).
    timeout_s : float
        How long to wait for the viewer to listen (s).

    Returns
    -------
    RerunProcess
        ``_popen`` is None when an existing viewer was reused.

    Raises
    ------
    ViewerError
        No display for a window (suggesting ``--save``/``--serve``), or rerun failed.
    """
    check_host(host)
    check_port("port", port)
    url = _grpc_url(host, port)
    if _accepts(host, port):
        return RerunProcess(pid=-1, grpc_url=url, web_url=None, _popen=None, reused=True)
    if not headless and not _has_display():
        raise ViewerError(_NO_DISPLAY)
    return _start_rerun(_viewer_args(host, port, headless), host, [port], url, None, timeout_s)


def _viewer_args(host: str, port: int, headless: bool) -> list[str]:
    """Command-line arguments of a native viewer bound to host:port."""
    args = [f"--port={port}", "--bind", host, "--expect-data-soon", "--hide-welcome-screen"]
    return [*args, "--headless"] if headless else args


def _server_args(host: str, port: int, web_port: int) -> list[str]:
    """Command-line arguments of a gRPC proxy and web viewer bound to host."""
    return ["--serve-web", "--bind", host, f"--port={port}", f"--web-viewer-port={web_port}"]


def start_server(*, host: str = DEFAULT_HOST, port: int = DEFAULT_GRPC_PORT,
                 web_port: int = DEFAULT_WEB_PORT, timeout_s: float = 30.0) -> RerunProcess:
    """Start a Rerun gRPC proxy and web-viewer server (``rerun --serve-web``) on ``host``.

    Both listen on ``host`` only (127.0.0.1 by default). Stop it with
    `RerunProcess.stop`; it is owned, so it also stops when ehvs ends. The proxy
    buffers what it receives (up to 1 GiB), so viewers connecting later still get
    the whole recording.

    Parameters
    ----------
    host : str
        Bind address of the gRPC proxy and the HTTP web viewer.
    port : int
        gRPC port.
    web_port : int
        HTTP port of the web viewer.
    timeout_s : float
        How long to wait for both ports to listen (s).
    """
    check_host(host)
    check_port("port", port)
    check_port("web_port", web_port)
    if port == web_port:
        raise EhvsError(f"port and web_port are both {port}; give two different ports")
    for p in (port, web_port):
        if _accepts(host, p):
            raise ViewerError(f"port {p} on {host} is already in use; choose another with "
                              f"--port/--web-port")
    url = _grpc_url(host, port)
    web = f"http://{_url_host(host)}:{web_port}/?url={urllib.parse.quote(url, safe='')}"
    return _start_rerun(_server_args(host, port, web_port), host, [port, web_port], url, web,
                        timeout_s)


def serve_until_interrupted(server: RerunProcess) -> int:
    """Wait until Ctrl-C, SIGTERM or SIGHUP (then stop the server) or until it exits.

    Returns the server's status when it exited by itself, 0 after Ctrl-C (the
    documented way to end it). SIGTERM and SIGHUP (`ehvs_analysis.interrupt`) stop the
    server and are re-raised, so ehvs exits 143 or 129.
    """
    try:
        return server.wait()
    except KeyboardInterrupt as exc:  # Ctrl-C is how a server is meant to end: status 0
        server.stop()
        if isinstance(exc, interrupt.Interrupted) and exc.signum != signal.SIGINT:
            raise
        return 0
