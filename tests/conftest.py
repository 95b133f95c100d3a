"""Which test modules `make test` runs one at a time, after the others ran two at a time (pytest-xdist).

These fly a simulated vehicle through MAVLink against the clock (a `skyfuse
sitl` at a speedup, capture windows cut by mission events, timeouts): a busy
neighbour on a 2-core machine makes a late message look like a wrong one, so
they run alone, as does the operator's flight-following test, which
missed a status once under that load. `python -m pytest` alone runs every module in one process.
"""

import pytest

SERIAL_MODULES = {
    "test_agent",
    "test_agent_cli",
    "test_agent_flight",
    "test_cli_fly",
    "test_demo",
    "test_deployment",
    "test_homing",
    "test_mavlink_bridge",
    "test_mavlink_mavproxy",
    "test_mavlink_signing",
    "test_mavlink_sitl",
    "test_operator",  # its flight statuses once stayed `planned` for 30 s while another module ran beside it
    "test_sitl",
    "test_sitl_mavsdk_server",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in SERIAL_MODULES:
            item.add_marker(pytest.mark.serial)
