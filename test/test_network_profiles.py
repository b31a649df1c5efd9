"""The Fast DDS profiles that `cst-ros launch` and `cst-ros run` give their processes."""

import xml.etree.ElementTree as ET

import pytest

from cst_ros.ros import network

NS = {"f": "http://www.eprosima.com"}


@pytest.mark.parametrize("text", [network.LOOPBACK_PROFILE, network.SUBNET_PROFILE])
def test_each_profile_sets_the_lease_and_the_writers_heartbeat(text):
    root = ET.fromstring(text.split("?>", 1)[1])  # well-formed, or Fast DDS ignores it all
    (participant,) = root.findall("f:profiles/f:participant", NS)
    assert participant.get("is_default_profile") == "true"
    lease = participant.find("f:rtps/f:builtin/f:discovery_config", NS)
    assert lease.find("f:leaseDuration/f:sec", NS).text == str(network.LEASE_SECONDS)
    (writer,) = root.findall("f:profiles/f:data_writer", NS)
    assert writer.get("is_default_profile") == "true"
    period = writer.find("f:times/f:heartbeatPeriod", NS)
    seconds = int(period.find("f:sec", NS).text) + int(period.find("f:nanosec", NS).text) / 1e9
    assert seconds == network.HEARTBEAT_PERIOD_NS / 1e9 == 0.1


def test_subnet_keeps_a_users_own_profile_and_replaces_ours(tmp_path):
    mine = str(tmp_path / "my_profile.xml")
    env = network.network_env("subnet", {network.PROFILE_ENV: mine})
    assert env[network.PROFILE_ENV] == mine
    ours = network.network_env("loopback", {})
    assert network.network_env("subnet", ours)[network.PROFILE_ENV] == network.subnet_profile()
