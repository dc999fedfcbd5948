import pytest
from simdrive.scenarios import split_scenes

from simdrive.world import World
from simdrive.world.human import record_human


@pytest.fixture(scope="session")
def mini_scenes():
    return split_scenes("navtest-mini")


@pytest.fixture(scope="session")
def human_logs(mini_scenes):
    """Each navtest-mini scene's world at t = 0 and its human log (built once per test process)."""
    built = {}
    for scene in mini_scenes:
        world = World.from_scene(scene)
        built[scene.token] = (world, record_human(world))
    return built
