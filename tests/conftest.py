"""Suite-wide test settings."""

from hypothesis import settings

# No per-example deadline: hypothesis's default (200 ms) turns a loaded CI machine into failures
# of pure-maths properties. Speed is measured in benchmarks/, never asserted in tests.
settings.register_profile("no-deadline", deadline=None)
settings.load_profile("no-deadline")
