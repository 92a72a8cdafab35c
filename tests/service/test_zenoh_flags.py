"""One Zenoh default for every command: scouting off, and a service that says so when nobody can reach it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from metric.zenoh_config import MULTICAST_SCOUTING, unreachable_warning, zenoh_config
from tests.utils.service import make_repo, running, settings_for


def test_every_command_and_client_has_the_one_scouting_default(monkeypatch: pytest.MonkeyPatch) -> None:
    import inspect

    from clients.sim_worker import Config as WorkerConfig
    from clients.zenoh_client import ZenohRewardClient
    from dpn.zenoh_router import RouterConfig
    from service.settings import Settings

    monkeypatch.delenv("DPN_ZENOH_SCOUTING", raising=False)
    assert MULTICAST_SCOUTING is False
    defaults = {
        "dpn serve": Settings().zenoh_scouting,
        "dpn sim-worker": WorkerConfig().zenoh_scouting,
        "dpn zenoh-router": RouterConfig().scouting,
        "ZenohRewardClient": inspect.signature(ZenohRewardClient).parameters["scouting"].default,
        "zenoh_config": inspect.signature(zenoh_config).parameters["multicast_scouting"].default,
    }
    assert set(defaults.values()) == {MULTICAST_SCOUTING}, defaults
    # The flag and the variable still turn it on, for a LAN.
    monkeypatch.setenv("DPN_ZENOH_SCOUTING", "true")
    assert Settings().zenoh_scouting is True


def test_the_config_carries_the_flags() -> None:
    config = zenoh_config("client", connect=["tcp/127.0.0.1:7447"])
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("mode")) == "client"
    with pytest.raises(ValueError, match="must look like tcp/"):
        zenoh_config(listen=["127.0.0.1:7447"])


def test_unreachable_only_without_endpoints_scouting_or_a_file() -> None:
    assert unreachable_warning([], [], False, None) is not None
    assert unreachable_warning(["tcp/127.0.0.1:7447"], [], False, None) is None
    assert unreachable_warning([], ["tcp/127.0.0.1:7447"], False, None) is None
    assert unreachable_warning([], [], True, None) is None
    assert unreachable_warning([], [], False, Path("zenoh.json5")) is None


def test_the_service_logs_a_line_when_no_one_can_reach_its_zenoh_session(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    repo = make_repo(tmp_path, versions=1)
    with caplog.at_level("WARNING", logger="dpn.service"), running(settings_for(repo, zenoh=True)):
        pass
    lines = [r.getMessage() for r in caplog.records if r.name == "dpn.service"]
    assert any("multicast scouting is off" in line and "--zenoh-listen" in line for line in lines), lines
