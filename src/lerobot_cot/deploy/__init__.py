"""Deployment helpers: LeRobot's async-inference policy server with plugin policies
(``lerobot-cot-policy-server``), and LeRobot's robot client with a clean Ctrl-C
(``lerobot-cot-robot-client``). The simulated robot for testing deployments is in
:mod:`lerobot_cot.robots`; ``lerobot-rollout`` (sync and RTC) needs nothing from here."""
