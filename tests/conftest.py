import signal

import pytest
from demo_bags import DemoBags
from fleet import Fleet

# A suite started in the background (`nohup ./flame test --all &`) inherits an ignored SIGINT, and so would every
# process it starts: the tests that stop a command as Ctrl-C does would then wait on one that never hears it.
signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def fleet(tmp_path):
    fleet = Fleet(tmp_path / "logs")
    yield fleet
    fleet.close()


@pytest.fixture(scope="session")
def demo_bags(tmp_path_factory) -> DemoBags:
    """Expert demonstrations recorded once per test run, shared by the tests (tests/demo_bags.py)."""
    return DemoBags(tmp_path_factory.mktemp("demo_bags") / "bags")
