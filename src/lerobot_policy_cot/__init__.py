"""Entry module that LeRobot's plugin discovery imports.

LeRobot imports a module named after every installed distribution whose name starts with
``lerobot_policy_``. The implementation lives in :mod:`lerobot_cot`; importing it registers the
``cot`` policy config with LeRobot's factory.
"""

import lerobot_cot  # noqa: F401
