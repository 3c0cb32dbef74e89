"""Generated map families: deterministic, connected, of the asked size; mixed into training worlds only
from seeds that no evaluation set uses."""

from __future__ import annotations

import numpy as np
import pytest

from scrimp_runtime.env.environment import EnvConfig, VectorScrimpEnv
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.world.families import FAMILIES, TRAINING_SEED_BIT, family_map
from scrimp_runtime.world.scenario import random_instance_on


@pytest.mark.parametrize("name", FAMILIES)
def test_family_maps_are_deterministic_connected_and_of_their_size(name):
    for side in (9, 17, 24, 32, 40):
        for seed in range(6):
            grid = family_map(name, side, seed)
            assert grid.shape == (side, side)
            assert grid == family_map(name, side, seed)
            labels = grid.components()
            assert labels.max() == 0, (name, side, seed)  # one region: every free cell reaches every other
            if side >= 17:  # (a 9x9 map may be a single room)
                assert 0.2 < grid.num_free / side**2 < 0.95, (name, side, seed, grid.num_free)
    assert family_map(name, 32, 1) != family_map(name, 32, 2)
    random_instance_on(family_map(name, 32, 0), 64, 0)  # 64 agents fit a 32x32 map of every family


def test_family_shapes_are_what_they_claim():
    maze = family_map("maze", 33, 0)
    free = ~maze.obstacles
    two_by_two = free[:-1, :-1] & free[1:, :-1] & free[:-1, 1:] & free[1:, 1:]
    assert not two_by_two.any()  # one-cell corridors: no open 2x2 square anywhere
    city = family_map("city", 40, 0)
    assert (~city.obstacles).sum() > (~maze.obstacles).sum()  # open streets, more free room than the maze


def test_bad_family_arguments_are_refused():
    for args, message in ((("tunnels", 20, 0), "unknown map family"), (("maze", 8, 0), "side >= 9"), (("maze", 20.0, 0), "side"),
                          (("maze", 20, -1), "seed"), (("maze", 20, 2**63), "seed"), (("maze", True, 0), "side")):
        with pytest.raises(ScrimpError, match=message):
            family_map(*args)
    for kwargs in ({"families": ("maze", "moon")}, {"families": ["maze"]}, {"family_probability": 0.5},
                   {"families": ("maze",), "family_probability": 1.5}, {"families": ("maze",), "family_sides": (8, 20)},
                   {"families": ("maze",), "family_sides": (30, 20)}):
        with pytest.raises(ScrimpError):
            EnvConfig(**kwargs)


def test_training_worlds_mix_families_in_from_seeds_no_evaluation_set_uses():
    config = EnvConfig(families=("maze", "rooms", "warehouse", "city"), family_probability=0.5)
    names = []
    for seed in range(300):
        grid = config.draw_instance(seed).grid
        family = grid.name.split("-")[0]
        names.append(family if family in FAMILIES else "random")
        if family in FAMILIES:
            _, side, map_seed = grid.name.split("-")
            assert 24 <= int(side) <= 32 and int(map_seed) & TRAINING_SEED_BIT  # never a seed below 2**32
    share = {name: names.count(name) / len(names) for name in set(names)}
    assert set(share) == {"random", *FAMILIES} and 0.4 < share["random"] < 0.6
    assert config.tile_shape() == (40, 40)
    assert EnvConfig(families=("maze",), family_probability=1.0, size=10, density=0.0).tile_shape() == (32, 32)
    env = VectorScrimpEnv(2, EnvConfig(families=("maze", "city"), family_probability=1.0))
    env.reset(seed=3)
    for _ in range(5):
        env.step(np.zeros(2 * env.config.num_agents, dtype=np.int64))
