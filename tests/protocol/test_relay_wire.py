"""The relay's wire models and access rules, as plain data."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from pds.protocol import keys
from pds.protocol.link_impairment import ImpairmentSpec
from pds.protocol.relay_wire import NetworkUpdate
from pds.protocol.transport import access_control_config, relay_access_control_config


def test_an_update_replaces_only_the_fields_it_gives() -> None:
    spec = ImpairmentSpec(delay_s=0.1, jitter_s=0.01, loss=0.2, reorder=False)
    update = NetworkUpdate(direction="upstream", delay_s=0.15)
    assert update.applied_to(spec) == ImpairmentSpec(0.15, 0.01, 0.2, False)
    assert update.directions() == ("upstream",)
    assert NetworkUpdate(loss=0.0).directions() == ("downstream", "upstream")


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ({}, "expected at least one of delay_s, jitter_s, loss, reorder"),
        ({"delay_s": float("nan")}, "finite number"),
        ({"loss": -0.1}, "greater than or equal to 0"),
        ({"jitter_s": "0.1"}, "valid number"),
        ({"reorder": "yes"}, "valid boolean"),
        ({"delay_s": 0.1, "extra": 1}, "Extra inputs are not permitted"),
    ],
)
def test_an_update_out_of_range_is_refused_with_the_reason(body: object, message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        NetworkUpdate.model_validate(body)


def test_the_relays_keys_cannot_be_a_robots() -> None:
    for key in (keys.RELAY_STATUS, keys.RELAY_CONFIG):
        assert keys.robot_of(key) is None
        assert not keys.relayed_query(key)
    assert keys.relayed_query("pds/arm1/control/status")
    assert keys.relayed_query("pds/arm1/active_task")
    assert not keys.relayed_query("pds/arm1/control/launch")
    assert not keys.relayed_query("pds/bad id/control/status")


def test_the_relays_rules_are_the_controllers_plus_its_own_keys() -> None:
    robots = ["arm1", "arm2"]
    controller, relay = access_control_config(robots), relay_access_control_config(robots)
    assert relay["default_permission"] == "deny"
    assert controller["rules"] == relay["rules"][: len(controller["rules"])]
    policies = {tuple(p["subjects"]): p["rules"] for p in relay["policies"]}
    for policy in controller["policies"]:
        granted = policies[tuple(policy["subjects"])]
        assert granted[: len(policy["rules"])] == policy["rules"]
        assert "relay-status" in granted
        assert ("relay-config" in granted) == (policy["subjects"] == ["operator"])
