"""``lerobot-cot-policy-server``: LeRobot's async-inference policy server, accepting ``cot``.

LeRobot's server (``lerobot.async_inference.policy_server``) refuses every policy type outside its
hard-coded ``SUPPORTED_POLICIES`` and never runs plugin discovery. This command runs plugin discovery,
adds ``cot`` to that list in place (LeRobot's module reads the same list object), and serves LeRobot's own ``PolicyServer`` with the same flags (``--host``, ``--port``,
``--fps``, ``--inference_latency``, ``--obs_queue_timeout``); LeRobot's code is not edited. It also
clears the policy's observation history when a new client says it is ready, so one client's last
frames never become the next one's history. Robots connect with LeRobot's client, or with
``lerobot-cot-robot-client`` (the same client and arguments, with a clean Ctrl-C)::

    lerobot-cot-policy-server --host=127.0.0.1 --port=8080
    lerobot-cot-robot-client --server_address=127.0.0.1:8080 \\
        --robot.type=cot_sim_pointmaze --policy_type=cot --pretrained_name_or_path=<checkpoint> \\
        --actions_per_chunk=8 --policy_device=cpu

SIGINT / SIGTERM stop it cleanly (exit 0). Needs the ``async`` extra (grpcio).
"""

from __future__ import annotations

import logging
import signal
import sys
import threading
from concurrent import futures
from typing import Any

from lerobot_cot.cli import one_line_errors, require

PROG = "lerobot-cot-policy-server"


def accept_plugin_policies() -> list[str]:
    """Run LeRobot's plugin discovery and add ``cot`` to the server's policy list; returns the list."""
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    import lerobot.async_inference.constants as constants

    import lerobot_cot  # noqa: F401  (registers cot even when discovery is switched off)

    if "cot" not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append("cot")  # in place: policy_server reads this same list
    return constants.SUPPORTED_POLICIES


def make_server(cfg: Any) -> tuple[Any, Any]:
    """(grpc server, LeRobot PolicyServer) for a ``PolicyServerConfig``; not started."""
    import grpc
    from lerobot.async_inference.policy_server import PolicyServer
    from lerobot.transport import services_pb2_grpc

    class CotPolicyServer(PolicyServer):
        def Ready(self, request: Any, context: Any) -> Any:  # noqa: N802 (gRPC method name)
            policy = getattr(self, "policy", None)
            if policy is not None:
                policy.reset()  # a new client: no history from the previous one
            return super().Ready(request, context)

    servicer = CotPolicyServer(cfg)
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4))
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(servicer, server)
    if server.add_insecure_port(f"{cfg.host}:{cfg.port}") == 0:
        raise OSError(f"cannot listen on {cfg.host}:{cfg.port} (in use?)")
    return server, servicer


def run(argv: list[str] | None = None) -> None:
    require("grpc", "async", "the async policy server")
    import draccus
    from lerobot.async_inference.configs import PolicyServerConfig
    from lerobot.utils.utils import init_logging

    init_logging()
    accepted = accept_plugin_policies()
    cfg = draccus.parse(PolicyServerConfig, args=sys.argv[1:] if argv is None else argv)
    server, servicer = make_server(cfg)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        logging.info("%s: signal %d, stopping", PROG, signum)
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    server.start()
    logging.info("%s: serving on %s:%d; policies accepted: %s", PROG, cfg.host, cfg.port, accepted)
    stop.wait()
    servicer.stop()
    server.stop(grace=1.0).wait()
    logging.info("%s: stopped", PROG)


main = one_line_errors(PROG)(run)


if __name__ == "__main__":
    main()
