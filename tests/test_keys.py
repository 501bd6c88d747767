"""protocol.keys: the key layout and its validation."""

import dataclasses

import pytest

from protocol.keys import (
    DEFAULT_ACTUATOR_ID,
    DEFAULT_PREFIX,
    Keys,
    check_id,
    check_prefix,
)


def test_default_layout():
    keys = Keys()
    assert (keys.prefix, keys.actuator_id) == (DEFAULT_PREFIX, DEFAULT_ACTUATOR_ID)
    assert keys.declaration == "cascade/actuator/steering/declaration"
    assert keys.error_sets == "cascade/actuator/steering/error_sets"
    assert keys.contract == "cascade/actuator/steering/contract"
    assert keys.liveliness == "cascade/actuator/steering/alive"
    assert keys.plant_state == "cascade/actuator/steering/bench/state"
    assert keys.command == "cascade/actuator/steering/bench/command"
    assert keys.events == "cascade/actuator/steering/events"
    assert keys.controller_liveliness("mpc-1") == "cascade/controller/mpc-1/alive"
    assert keys.any_controller_liveliness == "cascade/controller/*/alive"
    assert keys.all == "cascade/**"


def test_custom_prefix_and_id():
    keys = Keys(prefix="lab/rig_2", actuator_id="eps-front")
    assert keys.error_sets == "lab/rig_2/actuator/eps-front/error_sets"
    assert keys.all == "lab/rig_2/**"


def test_all_concrete_keys_distinct_and_under_prefix():
    keys = Keys()
    concrete = [
        keys.declaration,
        keys.error_sets,
        keys.contract,
        keys.liveliness,
        keys.plant_state,
        keys.command,
        keys.events,
        keys.controller_liveliness("c"),
    ]
    assert len(set(concrete)) == len(concrete)
    for key in concrete:
        assert key.startswith("cascade/")
        assert not set(key) & set("*$#?@ ")


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        Keys().prefix = "other"


@pytest.mark.parametrize(
    "prefix",
    ["", "/cascade", "cascade/", "a//b", "casc*de", "a/**", "a$b", "a#b", "a?b", "@/x", "a b", "a\tb", 3, None],
)
def test_bad_prefix(prefix):
    with pytest.raises(ValueError, match="prefix"):
        Keys(prefix=prefix)
    with pytest.raises(ValueError):
        check_prefix(prefix)


@pytest.mark.parametrize("actuator_id", ["", "a/b", "*", "**", "a$", "x?", "has space", "x" * 65, None])
def test_bad_actuator_id(actuator_id):
    with pytest.raises(ValueError, match="actuator_id"):
        Keys(actuator_id=actuator_id)


@pytest.mark.parametrize("controller_id", ["", "a/b", "*", "x" * 65])
def test_bad_controller_id(controller_id):
    with pytest.raises(ValueError, match="controller_id"):
        Keys().controller_liveliness(controller_id)


def test_check_id_returns_value():
    assert check_id("steering") == "steering"
    assert check_prefix("a/b/c") == "a/b/c"
