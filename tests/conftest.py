"""Suite-wide test settings."""

import pytest
from hypothesis import settings

# No per-example deadline: hypothesis's default (200 ms) turns a loaded CI machine into failures
# of pure-maths properties. Speed is measured in benchmarks/, never asserted in tests.
settings.register_profile("no-deadline", deadline=None)
settings.load_profile("no-deadline")

# `./dev test` runs the suite on two xdist workers (--dist loadgroup). The flights that alone take
# more than a core (nine vehicles, a fuzzing process, a relay thread, a browser) share one group,
# so they run one after another on one worker and never two at once; every other test, flights
# of three emulated vehicles included (half a core each at their speed-ups), goes to whichever
# worker is free.
HEAVY_FILES = frozenset(
    {
        "test_fly_plan.py",
        "test_fly_fuzz.py",
        "test_fly_signed.py",
        "test_fly_lossy.py",
        "test_fly_live.py",
        "test_live.py",
        "test_sitl_fuzz.py",
        "test_fly_forward.py",
    }
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.path.name in HEAVY_FILES:
            item.add_marker(pytest.mark.xdist_group("heavy"))
