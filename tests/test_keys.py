import pytest

from shared.errors import InputError
from shared.keys import CarKeys, FleetKeys


def test_car_keys_follow_the_wire_contract():
    k = CarKeys("lab", "car1")
    assert k.experience == "viable/lab/car1/experience"
    assert k.experience_replay == "viable/lab/car1/experience/replay"
    assert k.ack == "viable/lab/car1/ack"
    assert k.policy == "viable/lab/car1/policy"
    assert k.policy_latest == "viable/lab/car1/policy/latest"
    assert k.telemetry == "viable/lab/car1/telemetry"
    assert k.alive_actor == "viable/lab/car1/alive/actor"
    assert k.alive_learner == "viable/lab/car1/alive/learner"
    assert k.alive_recorder == "viable/lab/car1/alive/recorder"
    assert CarKeys("lab", "car1", root="team/viable").ack == "team/viable/lab/car1/ack"


def test_fleet_keys_use_a_wildcard_for_the_car():
    f = FleetKeys("lab")
    assert f.all_experience == "viable/lab/*/experience"
    assert f.all_policy == "viable/lab/*/policy"
    assert f.all_policy_latest == "viable/lab/*/policy/latest"
    assert f.all_alive_actors == "viable/lab/*/alive/actor"
    assert f.all_alive_recorder == "viable/lab/*/alive/recorder"
    assert f.car("c2") == CarKeys("lab", "c2")
    assert f.car_of("viable/lab/car7/experience") == "car7"
    assert f.car_of("viable/other/car7/experience") is None
    assert f.car_of("viable/lab/*/experience") is None


@pytest.mark.parametrize("bad", ["", "a/b", "*", "car*", "$x", "a b", "a?b", "a#b", "-lead", ".", "x" * 65, 3])
def test_bad_ids_are_refused_with_the_field_named(bad):
    with pytest.raises(InputError) as e:
        CarKeys("lab", bad)
    assert e.value.where == "car"
    with pytest.raises(InputError) as e:
        FleetKeys(bad)
    assert e.value.where == "fleet"


def test_bad_root_is_refused():
    for bad in ("", "a//b", "viable/*", "/viable"):
        with pytest.raises(InputError):
            CarKeys("lab", "car1", root=bad)
