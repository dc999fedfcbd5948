"""The simulated world: the only room of simdrive that imports highway-env."""

from simdrive.world.world import World, steps_of

__all__ = ["World", "steps_of"]
