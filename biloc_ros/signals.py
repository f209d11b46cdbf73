"""The one shutdown-safe main loop of every biloc_ros executable (``localizer``, ``replay``, ``record``).

The usual ``rclpy.spin(node)`` with rclpy's own signal handlers loses a SIGTERM about one time in six (the process
hangs in ``rcl_wait``), and leaving rclpy's handlers on with a ``spin_once`` loop sometimes exits 1 with "the given
context is not valid" (measured: ros-pip-facts section 6). The pattern measured clean 60 of 60 is:

1. ``rclpy.init(args, signal_handler_options=SignalHandlerOptions.NO)``: rclpy installs no handlers;
2. Python handlers for SIGINT and SIGTERM that only set a ``threading.Event``;
3. ``while not stop and rclpy.ok(): executor.spin_once(timeout_sec=0.1)``;
4. ``finally``: ``executor.shutdown()``, the caller's hook (join a worker thread, close a bag), ``node.destroy_node()``,
   ``rclpy.try_shutdown()``; the process exits 0 without a traceback.

Usage, in an executable's ``main``::

    def main(argv: list[str] | None = None) -> int:
        own, ros = signals.split_ros_args(sys.argv if argv is None else argv)
        opts = build_parser().parse_args(own[1:])   # the executable's own flags; argparse exits 2 on bad ones
        return signals.run(lambda stop: MyNode(opts, stop), ros, on_shutdown=MyNode.close)

``node_factory`` receives the :class:`Stop` handle: a worker thread of the node calls ``stop.request(code)`` when the
executable's work is done (the replayer at the end of its bags) or has failed, and the loop ends within 0.1 s. A second
signal during shutdown is ignored (the hook runs to completion: a bag being closed stays readable); SIGKILL remains the
escalation. An exception of a type in ``fatal`` raised by the factory or a callback is printed as one line
``<prog>: error: <message>`` on stderr and gives exit code 2; any other exception propagates after the cleanup.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any

from biloc_core.errors import BilocError

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Stop:
    """A stop request, set by SIGINT / SIGTERM or by the program itself, with the exit code ``run`` returns."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.code = 0
        self.signal: int | None = None  # the signal number that asked for the stop, None for a programmatic stop

    def request(self, code: int = 0) -> None:
        """Ask the main loop to end; the first request's code is kept (0 = success, 2 = usage / input error)."""
        if not self._event.is_set():
            self.code = code
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until a stop is requested or ``timeout`` seconds pass; True when one was requested. Worker threads
        use this instead of ``time.sleep`` so that they wake at once on a signal."""
        return self._event.wait(timeout)

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        if not self._event.is_set():
            self.signal = signum
        self.request(0)


def split_ros_args(argv: Sequence[str]) -> tuple[list[str], list[str]]:
    """Split a command line into the executable's own arguments and rcl's.

    rcl's arguments are the ``--ros-args ...`` sections (each ends at ``--`` or at the end of argv). Returns
    ``(own, ros)``, both starting with ``argv[0]``: ``own`` is everything outside those sections, for argparse;
    ``ros`` is ``argv[0]`` plus the sections, for ``rclpy.init``. Unlike ``rclpy.utilities.remove_ros_args``, this
    leaves an own argument that looks like rcl's deprecated bare remap rule (``replay --remap /a:=/b``) to the
    executable, and it never reaches rcl (which would apply it as a remap of the node's own topics).
    """
    argv = list(argv)
    own, ros = argv[:1], argv[:1]
    inside = False
    for arg in argv[1:]:
        if arg == "--ros-args":
            inside = True
            ros.append(arg)
        elif inside and arg == "--":
            inside = False
            ros.append(arg)
        elif inside:
            ros.append(arg)
        else:
            own.append(arg)
    return own, ros


def _prog() -> str:
    return os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "biloc_ros"


def run(
    node_factory: Callable[[Stop], Any],
    args: Sequence[str] | None = None,
    *,
    on_shutdown: Callable[[Any], None] | None = None,
    fatal: tuple[type[BaseException], ...] = (BilocError,),
    spin_timeout_s: float = 0.1,
) -> int:
    """Initialise rclpy without its signal handlers, build the node, spin it until SIGINT / SIGTERM, ``stop.request``
    or an external ``rclpy.shutdown``, then clean up in the safe order. Returns the exit code (``stop.code``, 0 after a
    signal; 2 after a ``fatal`` error).

    ``args``: the full argv including ``--ros-args ...`` (None = ``sys.argv``). ``node_factory(stop)`` returns an
    ``rclpy.node.Node`` (a LifecycleNode works). ``on_shutdown(node)`` runs after the executor stopped and before the
    node is destroyed: join worker threads and flush files there; it may still log and publish.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    stop = Stop()
    previous = {sig: signal.signal(sig, stop._on_signal) for sig in _SIGNALS}
    rclpy.init(args=list(args) if args is not None else None, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    executor = None
    try:
        try:
            node = node_factory(stop)
            executor = SingleThreadedExecutor()
            executor.add_node(node)
            while not stop.is_set() and rclpy.ok():
                executor.spin_once(timeout_sec=spin_timeout_s)
        except ExternalShutdownException:
            pass
        except fatal as err:
            print(f"{_prog()}: error: {err}", file=sys.stderr, flush=True)
            stop.request(2)
        finally:
            if executor is not None:
                executor.shutdown()
            if node is not None and on_shutdown is not None:
                on_shutdown(node)
    except fatal as err:  # raised by the shutdown hook
        print(f"{_prog()}: error: {err}", file=sys.stderr, flush=True)
        stop.code = stop.code or 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return stop.code
