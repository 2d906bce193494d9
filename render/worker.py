"""A :class:`~render.bridge.Bridge` in its own process, so drawing overlaps the caller's work.

TinyRenderer draws on one core, and in a run it is most of the wall time (``bench step``: about
0.7 ms per 32-px camera, three cameras per equipped vehicle, at 20 Hz), while the run's own process
steps SUMO, reads every vehicle's sensors and runs the model. :class:`BridgeWorker` has the bridge's
verbs (``sync`` / ``render`` / ``tick`` / ``close``) and two more, :meth:`BridgeWorker.submit`
(send a frame's states and the vehicles to draw; returns at once) and :meth:`BridgeWorker.collect`
(wait for that frame's images), so the frame loop can read the sensors while the worker draws.

The worker runs the very same :class:`Bridge` on the same net and config (built from the pickled
:class:`NetLayout` and :class:`BridgeConfig`), so the pixels are the in-process bridge's, byte for
byte (``tests/render/test_worker.py``). Frames are drawn in the order submitted; a render error in
the worker comes back as the same :class:`RenderError` at ``collect``. The worker is a fresh
interpreter (``python -m render.worker FD``: no copy of SUMO's or torch's state, and unlike
multiprocessing's ``spawn`` it never re-imports the caller's script) talking over a socket pair; it
ends when the caller closes it (the context manager's exit) or when the caller's end of the socket
goes away (the caller died).
"""
from __future__ import annotations

import os
import queue
import socket
import subprocess
import sys
import threading
import traceback
from collections.abc import Iterable
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np

from render.bridge import Bridge, BridgeConfig, distance_to_nearest
from render.errors import RenderError
from render.poses import VehicleState
from render.scene import NetLayout

_START_TIMEOUT_S = 120.0  # building a big OSM net's scene takes seconds; a dead child must not hang us
_SOCKET_BUFFER_BYTES = 8 << 20  # a frame's states and pictures fit in the kernel's buffers: sends return at once


def _serve(conn: Any, layout: NetLayout, config: BridgeConfig) -> None:
    """The worker's loop: one request at a time, one reply each, until "close" or a closed pipe."""
    try:
        bridge = Bridge(layout, config)
    except BaseException as exc:  # the caller raises it: the net cannot be drawn
        conn.send(("error", type(exc).__name__, str(exc)))
        return
    conn.send(("ready", bridge.origin_xy))
    try:
        while True:
            try:
                request = conn.recv()
            except (EOFError, OSError):  # the caller is gone
                return
            kind = request[0]
            if kind == "close":
                return
            try:
                if kind == "frame":  # sync for all the groups' vehicles, then one reply per group
                    _, states, groups = request
                    mirrored = bridge.sync(states, [e for g in groups for e in g])
                    for g in groups:
                        conn.send(("ok", {e: bridge.render(e) for e in g if e in mirrored}))
                elif kind == "sync":
                    conn.send(("ok", bridge.sync(request[1], request[2])))
                elif kind == "render":
                    conn.send(("ok", bridge.render(request[1])))
                else:
                    conn.send(("error", "RenderError", f"unknown request {kind!r}"))
            except (BrokenPipeError, ConnectionResetError):  # the caller is gone
                return
            except RenderError as exc:
                conn.send(("error", "RenderError", str(exc)))
            except Exception as exc:  # anything else: the caller gets its text, the worker goes on
                conn.send(("error", type(exc).__name__, "".join(traceback.format_exception_only(exc)).strip()))
    finally:
        bridge.close()
        conn.close()


class BridgeWorker:
    """A bridge in a child process; see the module docstring. Use as a context manager."""

    def __init__(self, net: NetLayout, config: BridgeConfig | None = None) -> None:
        self.config = config or BridgeConfig()
        self.net_path = net.path
        mine, theirs = socket.socketpair()
        package_root = str(Path(__file__).resolve().parent.parent)  # where `render` is importable from
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (package_root, os.environ.get("PYTHONPATH")) if p)}
        try:
            self._proc: subprocess.Popen | None = subprocess.Popen(
                [sys.executable, "-m", "render.worker", str(theirs.fileno())], pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, env=env)  # pybullet prints to stdout
        finally:
            theirs.close()
        _grow_buffers(mine)
        self._conn = Connection(mine.detach())
        # Replies are read as they come by a thread of their own: a worker never waits to send
        # pictures while this process waits to send it the next frame (a deadlock once both
        # messages outgrow the socket's buffers, as a frame of a 1,000-vehicle net does)
        self._replies: queue.Queue = queue.Queue()
        self._reader = threading.Thread(target=self._read_replies, name="risk-plugin-render-replies", daemon=True)
        self._reader.start()
        self._send((net, self.config))
        self._pending: list[int] = []  # tickets submitted and not yet collected, oldest first
        self._done: dict[int, dict[str, dict[str, np.ndarray]]] = {}
        self._next = 0
        try:
            reply = self._recv(timeout=_START_TIMEOUT_S)
        except RenderError:
            self._kill()
            raise
        self.origin_xy: tuple[float, float] = reply[1]

    # -- the bridge's verbs ------------------------------------------------------------------
    def sync(self, states: Iterable[VehicleState], equipped_ids: Iterable[str]) -> set[str]:
        self._drain()
        self._send(("sync", list(states), list(dict.fromkeys(equipped_ids))))
        return self._recv()[1]

    def render(self, ego_id: str) -> dict[str, np.ndarray]:
        self._drain()
        self._send(("render", ego_id))
        return self._recv()[1]

    def tick(self, states: Iterable[VehicleState], equipped_ids: Iterable[str]) -> dict[str, dict[str, np.ndarray]]:
        return self.collect(self.submit(states, equipped_ids))

    # -- overlapped ---------------------------------------------------------------------------
    def submit(self, states: Iterable[VehicleState], equipped_ids: Iterable[str]) -> int:
        """Send one frame (sync these states, draw these vehicles) and return its ticket at once."""
        return self.submit_groups(states, [list(dict.fromkeys(equipped_ids))])[0]

    def submit_groups(self, states: Iterable[VehicleState], groups: list[list[str]]) -> list[int]:
        """One frame, one sync for every group's vehicles, then each group drawn in turn (a ticket
        each, in order): the first group's pictures can be fetched before the others are drawn.
        Only the states the bridge would mirror (within ``range_m`` of a vehicle drawn, in their
        order) are sent: the same sync, a fraction of the message on a big net."""
        groups = [list(dict.fromkeys(g)) for g in groups]
        states = list(states)
        wanted = {e for g in groups for e in g}
        egos = [st for st in states if st.vehicle_id in wanted]
        if egos:
            near = distance_to_nearest(states, egos) <= self.config.range_m
            states = [st for st, keep in zip(states, near, strict=True) if keep]
        self._send(("frame", states, groups))
        tickets = list(range(self._next, self._next + len(groups)))
        self._next += len(groups)
        self._pending.extend(tickets)
        return tickets

    def collect(self, ticket: int) -> dict[str, dict[str, np.ndarray]]:
        """{vehicle: {camera: H×W×3 uint8}} of a submitted frame (waits for it, and for the ones before)."""
        while ticket not in self._done:
            if not self._pending:
                raise RenderError(f"render ticket {ticket} was never submitted or was already collected")
            self._take_oldest()
        return self._done.pop(ticket)

    def close(self) -> None:
        """End the worker (idempotent)."""
        if self._proc is None:
            return
        try:
            self._conn.send(("close",))
        except (OSError, ValueError):  # the pipe is already gone
            pass
        try:
            self._proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass
        self._kill()

    def __enter__(self) -> BridgeWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------------------
    def _drain(self) -> None:
        """Collect every frame still in flight, so a direct request's reply is its own."""
        while self._pending:
            self._take_oldest()

    def _take_oldest(self) -> None:
        """The reply of the oldest frame in flight (replies come in the order frames were sent)."""
        self._done[self._pending.pop(0)] = self._recv()[1]

    def _send(self, request: tuple) -> None:
        if self._proc is None:
            raise RenderError("bridge is closed")
        try:
            self._conn.send(request)
        except (OSError, ValueError) as exc:
            raise RenderError(f"the render worker is gone ({exc})") from None

    def _read_replies(self) -> None:
        """The reader thread: every reply into the queue, then the reason it stopped."""
        conn = self._conn
        while True:
            try:
                self._replies.put(conn.recv())
            except (EOFError, OSError) as exc:
                self._replies.put(("gone", type(exc).__name__))
                return

    def _recv(self, timeout: float | None = None) -> tuple:
        try:
            reply = self._replies.get(timeout=timeout)
        except queue.Empty:
            raise RenderError("the render worker did not start") from None
        if reply[0] == "gone":
            self._replies.put(reply)  # every later call says so too
            code = self._proc.poll() if self._proc is not None else None
            raise RenderError(f"the render worker died (exit code {code}; {reply[1]})")
        if reply[0] == "error":
            raise RenderError(reply[2])
        return reply

    def _kill(self) -> None:
        if self._proc is not None:
            if self._proc.poll() is None:
                self._proc.kill()
                self._proc.wait(timeout=5.0)
            self._proc = None
        self._conn.close()


def _grow_buffers(sock: socket.socket) -> None:
    for option in (socket.SO_SNDBUF, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, _SOCKET_BUFFER_BYTES)
        except OSError:  # the system's limit is lower: the reader thread keeps it correct anyway
            pass


def main(argv: list[str] | None = None) -> None:
    """The worker process: ``python -m render.worker FD`` (FD: its end of the socket pair)."""
    fd = int((argv or sys.argv[1:])[0])
    _grow_buffers(socket.socket(fileno=os.dup(fd)))  # the same socket: its options are the pair end's
    conn = Connection(fd)
    try:
        net, config = conn.recv()
    except (EOFError, OSError):
        return
    _serve(conn, net, config)


if __name__ == "__main__":
    main()
