"""Test-session settings.

Hypothesis: the suite runs a *derandomized* profile by default, so CI draws the same
examples on every run and a red CI always means a change, never a new draw.  To search for
new failing cases (and then pin each one with ``@example``), run with
``HYPOTHESIS_PROFILE=explore``: random draws and 10 x the examples.
"""

import os

from hypothesis import settings

settings.register_profile("derandomized", derandomize=True, database=None, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None,
                          max_examples=10 * settings.default.max_examples)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "derandomized"))
