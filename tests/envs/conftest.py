"""Session-scoped fixtures of the env tests: one compiled rollout per scenario (see ``scenario_runs``)."""

import pytest
from scenario_runs import build_complex_run, build_medium_run


@pytest.fixture(scope="session")
def medium_run():
    return build_medium_run()


@pytest.fixture(scope="session")
def complex_run():
    return build_complex_run()
