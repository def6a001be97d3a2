"""How the suite is spread over the two xdist workers (``--dist loadgroup --no-loadscope-reorder``,
scripts/test.sh).

Each module is one unit of work (its module-scoped fixtures -- flights, plans -- are made once),
except test_daemon_service.py, whose tests are units of their own, and the units go out in the
order below, not by size.  Why: the two Monte Carlo draws (one unit) keep both cores busy for
~200 s on their own worker processes, while the daemon's end-to-end tests (~6 min in all) mostly
wait on the emulator's clock.  Run one by one on the other worker meanwhile they overlap with
the Monte Carlo; as one file (``--dist loadfile``) they ran wherever its turn fell and one
worker ran the tail alone (10 min 47 s at 1e9373c, 12 min 25 s of CPU over 2 cores), and with
the two draws spread onto both workers at once each took 202 s instead of 99 s (11 min 32 s).
Without xdist (plain ``pytest``) the hook only reorders modules, each kept contiguous.
"""

from __future__ import annotations

import pytest

SPREAD = ("test_daemon_service.py",)
ORDER = ("test_montecarlo.py", "test_daemon_service.py", "test_daemon_sitl.py")  # then the rest, as collected


def _module(item) -> str:
    return item.nodeid.split("::", 1)[0].rsplit("/", 1)[-1]


def _rank(module: str) -> int:
    return ORDER.index(module) if module in ORDER else len(ORDER)


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    # A stable sort: the collection order within a rank, every module's tests kept together.
    items.sort(key=lambda it: _rank(_module(it)))
    for it in items:
        m = _module(it)
        if m not in SPREAD:
            it.add_marker(pytest.mark.xdist_group(m))
