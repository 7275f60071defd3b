"""ogm-infer runtime: occupancy grid map prediction without torch.

Importing this package (and everything it imports) must never import torch; the runtime image
ships without it. See ``ogm_infer.geometry`` for the one definition of grid and pose conventions.
"""

__version__ = "0.1.0"
