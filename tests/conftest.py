import pytest

from fleet import Fleet


@pytest.fixture
def fleet(tmp_path):
    fleet = Fleet(tmp_path / "logs")
    yield fleet
    fleet.close()


