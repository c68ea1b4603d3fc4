import pytest

from companion.model import load_vehicle


@pytest.fixture(scope="session")
def vehicle():
    return load_vehicle()
