"""``lerobot-cot-robot-client``: LeRobot's async-inference robot client, stopping cleanly on Ctrl-C.

LeRobot's client (``python -m lerobot.async_inference.robot_client``) stops when SIGINT raises
``KeyboardInterrupt`` in its control loop, wherever the main thread is. Raised while a ``with`` statement
enters a lock (CPython's known hazard: an exception between the lock's acquire and the ``with`` body),
it leaves one of gRPC's channel locks held. The receiver thread then waits for that lock forever, and the
client hangs in ``action_receiver_thread.join()``.

This command runs LeRobot's own client, with exactly its arguments, and changes one thing. From a
successful handshake on, the first SIGINT stops the client's loops: the handler sets a plain flag that
``running`` (what both loops check) reads beside ``shutdown_event``, and the control loop then sets
``shutdown_event`` itself. Both loops finish their tick, and the client stops as LeRobot's does: robot
disconnected, channel closed, receiver joined. A second SIGINT interrupts at once, as LeRobot's client
does. Before the handshake (connecting the robot, reaching the server), and in a process that ignores
SIGINT, SIGINT behaves as before. LeRobot's code is not edited::

    lerobot-cot-robot-client --server_address=127.0.0.1:8080 --robot.type=cot_sim_pointmaze \\
        --policy_type=cot --pretrained_name_or_path=<checkpoint> --actions_per_chunk=8 --policy_device=cpu

Needs the ``async`` extra (grpcio).
"""

from __future__ import annotations

import signal
import sys
import threading
from typing import Any

from lerobot_cot.cli import one_line_errors, require

PROG = "lerobot-cot-robot-client"


def graceful_client_class(base: type) -> type:
    """A subclass of LeRobot's ``RobotClient`` (``base``) whose first SIGINT stops its loops, after which the
    control loop sets its ``shutdown_event``."""

    class GracefulRobotClient(base):
        stopped_by_signal = False
        _previous_sigint: Any = None
        _installed: Any = None

        @property
        def running(self) -> bool:
            # the handler's flag, read without a lock, beside LeRobot's event (what both loops check)
            return not self.stopped_by_signal and super().running

        def start(self) -> bool:
            started = super().start()  # clears shutdown_event: install the handler only after it
            previous = signal.getsignal(signal.SIGINT)
            # signals reach the main thread only; a process that ignores SIGINT keeps ignoring it
            if started and threading.current_thread() is threading.main_thread() and previous is not signal.SIG_IGN:
                self._previous_sigint = signal.default_int_handler if previous is None else previous  # None: set in C

                def request_stop(_signum: int, _frame: Any) -> None:
                    # A plain attribute, then the old handler back: no lock (Event.set takes one the main
                    # thread may hold), no write (it may collide with the write it interrupted), no raise.
                    self.stopped_by_signal = True
                    self._restore_sigint()  # a second Ctrl-C interrupts at once, as LeRobot's client does

                self._installed = request_stop
                signal.signal(signal.SIGINT, request_stop)
            return started

        def _restore_sigint(self) -> None:
            if self._installed is not None and signal.getsignal(signal.SIGINT) is self._installed:
                signal.signal(signal.SIGINT, self._previous_sigint)
            self._installed = None

        def control_loop(self, task: str, verbose: bool = False) -> Any:
            try:
                return super().control_loop(task, verbose)
            finally:
                if self.stopped_by_signal:  # out of the handler now: LeRobot's own stop flag, set as it sets it
                    self.shutdown_event.set()
                    self.logger.info("SIGINT: control loop stopped; disconnecting the robot (Ctrl-C again to interrupt)")

        def stop(self) -> None:
            try:
                super().stop()
            finally:
                self._restore_sigint()

    GracefulRobotClient.__name__ = GracefulRobotClient.__qualname__ = f"Graceful{base.__name__}"
    return GracefulRobotClient


def run(argv: list[str] | None = None) -> None:
    """Parse LeRobot's ``RobotClientConfig`` from ``argv`` (default: the command line) and run LeRobot's
    ``async_client`` with :func:`graceful_client_class`'s client."""
    require("grpc", "async", "the async robot client")
    import draccus
    from lerobot.async_inference import robot_client
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()  # as LeRobot's own __main__ does: plugin robots and policies
    cfg = draccus.parse(robot_client.RobotClientConfig, args=sys.argv[1:] if argv is None else argv)
    lerobot_client = robot_client.RobotClient
    # async_client looks RobotClient up in its module when it runs: swap it in for this call only
    robot_client.RobotClient = graceful_client_class(lerobot_client)
    try:
        robot_client.async_client(cfg)
    finally:
        robot_client.RobotClient = lerobot_client


main = one_line_errors(PROG)(run)


if __name__ == "__main__":
    main()
