"""The synthetic roads and logs of the scoring tests (tests/conftest.py) are consistent."""

from __future__ import annotations

from tests.conftest import curved_log, straight_log


def test_synthetic_logs_are_consistent() -> None:
    log = straight_log()
    assert log.geometry.in_drivable(log.ego[:, :2]).all()
    clog = curved_log()
    assert clog.geometry.in_drivable(clog.ego[:, :2]).all()
