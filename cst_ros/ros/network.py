"""Which network interfaces a run's DDS participants listen on: loopback only by default.

``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` limits discovery, not what listens: Fast DDS
still binds its UDP sockets to 0.0.0.0 and to every interface's address.  The
``loopback`` network is a Fast DDS XML profile (the rmw of the PyPI wheels, rmw_fastrtps
with Fast DDS 2.14, reads ``FASTRTPS_DEFAULT_PROFILES_FILE``; ``FASTDDS_...`` is 3.x):
shared memory plus a UDPv4 transport whose interface allow-list is 127.0.0.1, with the
builtin transports off.  Measured with ``ss -uapn`` (issue 10): with that profile and the
discovery range SUBNET every socket of a participant is bound to 127.0.0.1 or to the
discovery multicast group, which is joined on ``lo`` only; with the range LOCALHOST the
rmw adds send sockets on 0.0.0.0 and on the external address, so this mode sets SUBNET
(on loopback only, that is this host).

``subnet`` is what ROS 2 does by default (every interface, multicast discovery) with only
the participant lease (7 s instead of 20 s, see ``LEASE_SECONDS``) and the writers'
heartbeat period (``HEARTBEAT_PERIOD_NS``) of ours; it keeps a
``FASTRTPS_DEFAULT_PROFILES_FILE`` of the user's own.  Other RMW implementations ignore
the profile.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from collections.abc import Mapping

NETWORKS = ("loopback", "subnet")
NETWORK_ENV = "CST_ROS_NETWORK"  # the default of --network
PROFILE_ENV = "FASTRTPS_DEFAULT_PROFILES_FILE"

LOOPBACK_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<!-- cst_ros: DDS on this host only (shared memory + UDPv4 on 127.0.0.1) -->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>cst_ros_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>cst_ros_loopback_udp</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="cst_ros_loopback" is_default_profile="true">
      <rtps>
@LEASE@
        <userTransports>
          <transport_id>cst_ros_shm</transport_id>
          <transport_id>cst_ros_loopback_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
@WRITER@
  </profiles>
</dds>
"""


# A participant that stops announcing itself (a frozen process, a host gone) is dropped by
# the others when its lease ends: 7 s instead of Fast DDS's 20 s, so that a frozen node on
# another host leaves the graph in time for the lead to name it within 10 s (its own host's
# launch sees it in /proc after 5 s).  Announced every second, a network cut of 5 s stays
# shorter than any lease (a 6 s lease announced every 2 s dropped the participants of a
# host cut for 5 s, test_network.py, and the run lost messages)
LEASE_SECONDS, ANNOUNCEMENT_SECONDS = 7, 1
_LEASE = f"""        <builtin>
          <discovery_config>
            <leaseDuration><sec>{LEASE_SECONDS}</sec></leaseDuration>
            <leaseAnnouncement><sec>{ANNOUNCEMENT_SECONDS}</sec></leaseAnnouncement>
          </discovery_config>
        </builtin>"""
# A reliable reader acknowledges what it got when the writer's heartbeat asks, every 3 s
# by Fast DDS's default: a node's stop waited for the acknowledgement of its final counts
# (up to shutdown.FINAL_ACK_S) and the launch's monitor did again after it, so a launch
# spent ~6 s of its 14 s in stopping.  Every 0.1 s (rmw_fastrtps starts a writer's QoS
# from the default profile's): the stop took ~1 s, a launch 8 s, and a sample lost on
# the wire is repaired 30x sooner; a writer with nothing unacknowledged sends none.
HEARTBEAT_PERIOD_NS = 100_000_000
_WRITER = f"""    <data_writer profile_name="cst_ros_writer" is_default_profile="true">
      <times>
        <heartbeatPeriod><sec>0</sec><nanosec>{HEARTBEAT_PERIOD_NS}</nanosec></heartbeatPeriod>
      </times>
    </data_writer>"""
LOOPBACK_PROFILE = LOOPBACK_PROFILE.replace("@LEASE@", _LEASE).replace("@WRITER@", _WRITER)
# subnet: every interface, as ROS 2 by default; only the lease and the heartbeat are ours
SUBNET_PROFILE = f"""<?xml version="1.0" encoding="UTF-8" ?>
<!-- cst_ros: DDS on every interface (Fast DDS's default transports), our lease and heartbeat -->
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <participant profile_name="cst_ros_subnet" is_default_profile="true">
      <rtps>
{_LEASE}
      </rtps>
    </participant>
{_WRITER}
  </profiles>
</dds>
"""
_OURS = "cst_ros_fastdds_"


def default_network(environ: Mapping[str, str] | None = None) -> str:
    """``$CST_ROS_NETWORK`` or ``loopback``; ValueError for another value."""
    value = (os.environ if environ is None else environ).get(NETWORK_ENV) or "loopback"
    if value not in NETWORKS:
        raise ValueError(f"${NETWORK_ENV}: expected one of {list(NETWORKS)}, got {value!r}")
    return value


def _profile_file(name: str, text: str) -> str:
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), f"{_OURS}{name}_{digest}.xml")
    if not os.path.isfile(path):  # written once per content, atomically
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".xml")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    return path


def loopback_profile() -> str:
    """Path of the loopback profile file."""
    return _profile_file("loopback", LOOPBACK_PROFILE)


def subnet_profile() -> str:
    """Path of the subnet profile file (Fast DDS's transports, our lease and heartbeat)."""
    return _profile_file("subnet", SUBNET_PROFILE)


def network_env(network: str, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default ``os.environ``) with the entries that put a process's participants
    on ``network``; ``subnet`` drops an inherited loopback profile of ours (a user's own
    profile stays)."""
    if network not in NETWORKS:
        raise ValueError(f"network: expected one of {list(NETWORKS)}, got {network!r}")
    env = dict(os.environ if base is None else base)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
    if network == "loopback":
        env[PROFILE_ENV] = loopback_profile()
    elif not env.get(PROFILE_ENV) or os.path.basename(env[PROFILE_ENV]).startswith(_OURS):
        env[PROFILE_ENV] = subnet_profile()  # a user's own profile stays
    return env
