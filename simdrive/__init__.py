"""simdrive: a closed-loop, reactive driving benchmark on highway-env."""
__version__ = "0.1.0"

import gymnasium as _gymnasium

# The env is imported lazily by gymnasium when made; registering only records the entry point.
if "simdrive/SimDrive-v0" not in _gymnasium.registry:
    _gymnasium.register(id="simdrive/SimDrive-v0", entry_point="simdrive.env:SimDriveEnv")
