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

``subnet`` is what ROS 2 does by default (every interface, multicast discovery); it keeps
a ``FASTRTPS_DEFAULT_PROFILES_FILE`` of the user's own.  Other RMW implementations ignore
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
        <userTransports>
          <transport_id>cst_ros_shm</transport_id>
          <transport_id>cst_ros_loopback_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
"""


def default_network(environ: Mapping[str, str] | None = None) -> str:
    """``$CST_ROS_NETWORK`` or ``loopback``; ValueError for another value."""
    value = (os.environ if environ is None else environ).get(NETWORK_ENV) or "loopback"
    if value not in NETWORKS:
        raise ValueError(f"${NETWORK_ENV}: expected one of {list(NETWORKS)}, got {value!r}")
    return value


def loopback_profile() -> str:
    """Path of the loopback profile file (written once per content, atomically)."""
    digest = hashlib.sha256(LOOPBACK_PROFILE.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), f"cst_ros_fastdds_loopback_{digest}.xml")
    if not os.path.isfile(path):
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".xml")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(LOOPBACK_PROFILE)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    return path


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
    elif os.path.basename(env.get(PROFILE_ENV, "")).startswith("cst_ros_fastdds_loopback_"):
        del env[PROFILE_ENV]
    return env
