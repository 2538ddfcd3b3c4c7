"""Runs lerobot-cot-robot-client's client N times in this one process, for the test that interrupts each
run with a SIGINT (tests/test_deploy.py). Prints only markers on stdout: ``start i`` before run i, then
``stopped i`` when it returned, or ``interrupted i`` when a KeyboardInterrupt left the client instead.

    python tests/robot_client_loop.py N ARG...      # {i} in an argument: the run's number
"""

import sys

from lerobot_cot.deploy.robot_client import run

if __name__ == "__main__":
    runs, template = int(sys.argv[1]), sys.argv[2:]
    for i in range(runs):
        print(f"start {i}", flush=True)
        try:
            run([a.replace("{i}", str(i)) for a in template])
        except KeyboardInterrupt:
            print(f"interrupted {i}", flush=True)
            sys.exit(1)
        print(f"stopped {i}", flush=True)
