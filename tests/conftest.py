"""Test-session settings.

Hypothesis: the suite runs a *derandomized* profile by default, so CI draws the same
examples on every run and a red CI always means a change, never a new draw.  To search for
new failing cases (and then pin each one with ``@example``), run with
``HYPOTHESIS_PROFILE=explore``: random draws and 10 x the examples.
"""

import os
from pathlib import Path

import pytest
from hypothesis import settings

settings.register_profile("derandomized", derandomize=True, database=None, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None,
                          max_examples=10 * settings.default.max_examples)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "derandomized"))


@pytest.fixture
def blind_pair_world(tmp_path: Path) -> Path:
    """Two robots of the ideal arena 0.5 m apart, facing each other, 6 steps: they see no
    wall (no landmark, no phantom share, no shared boundary mapped)."""
    world = tmp_path / "pair.toml"
    world.write_text('extends = "paper-ideal"\n'
                     '[[robots]]\nid = "a"\nstart_pose = [1.0, 1.0, 0.0]\n'
                     'schedule = [[0.05, 0.0, 6]]\n'
                     '[[robots]]\nid = "b"\nstart_pose = [1.5, 1.0, 180.0]\n'
                     'schedule = [[0.05, 0.0, 6]]\n')
    return world
