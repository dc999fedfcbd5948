import os

import pytest
from hypothesis import settings
from simdrive.scenarios import split_scenes

from simdrive.world import World
from simdrive.world.human import record_human

# Property tests explore new random draws locally; in CI (CI=true) they draw the same examples every run, so a
# rare draw cannot turn a submission red by chance (HYPOTHESIS_PROFILE=ci/dev picks either explicitly).
settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("dev")
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci" if os.environ.get("CI") else "dev"))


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
