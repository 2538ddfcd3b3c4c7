"""COT Policy for LeRobot: conditional optimal-transport flow matching (Sochopoulos et al., 2025).

Importing this package registers the ``cot`` policy config with LeRobot's factory; LeRobot resolves
``modeling_cot.CotPolicy`` and ``processor_cot.make_cot_pre_post_processors`` by naming convention.
"""

from .configuration_cot import CotConfig

__all__ = ["CotConfig"]
__version__ = "0.1.0"
