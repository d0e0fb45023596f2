"""Test-wide settings.

Hypothesis: no per-example deadline and no too_slow health check by default. On a loaded CI
machine (2 shared cores) a property test can be descheduled for a second; that says nothing about
the property, and Hypothesis would report it as a failure. Tests that set their own @settings
inherit these defaults for the fields they do not set.
"""

from hypothesis import HealthCheck, settings

settings.register_profile("ci", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("ci")
