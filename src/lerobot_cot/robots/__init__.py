"""Simulated robots for LeRobot's deployment tools (``lerobot-rollout``, the async robot client).

``--robot.type=cot_sim_pointmaze`` (:class:`.config_cot_sim_pointmaze.CotSimPointMazeConfig`) is the
point-mass maze behind LeRobot's ``Robot`` interface, so a deployment can be tested on a CPU with no
hardware. The config is registered when :mod:`lerobot_cot` is imported; LeRobot finds the robot class
(:class:`.cot_sim_pointmaze.CotSimPointMaze`) by the config's name minus ``Config``; MuJoCo loads on
``connect()``.
"""
