"""Test-wide settings.

Hypothesis: no per-example deadline and no too_slow health check by default. On a loaded CI
machine (2 shared cores) a property test can be descheduled for a second; that says nothing about
the property, and Hypothesis would report it as a failure. Tests that set their own @settings
inherit these defaults for the fields they do not set. With CI=true the examples are derived
from each test's name instead of a random seed.
"""

import os

from hypothesis import HealthCheck, settings

# Under CI=true the examples are derandomized: a CI run must pass or fail the same way every
# time, so a property that fails does so on every run and on the developer's machine too.
settings.register_profile("ci", deadline=None, suppress_health_check=[HealthCheck.too_slow],
                          derandomize=os.environ.get("CI", "").lower() == "true")
settings.load_profile("ci")
