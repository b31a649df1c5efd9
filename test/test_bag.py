"""Tests of the MCAP bag layer: schema, writer, reader/recover, recorder, player, CLI.

Bags are read back with the ``mcap`` library and decoded with
``mcap_ros2.decoder.DecoderFactory`` -- independent of our writer -- and every
message of every topic is decoded.  Recorder and player run as real processes
on an isolated ROS domain with localhost discovery; waits are on process exits,
graph matches (inside the helpers) and file state, never fixed sleeps.
"""

from __future__ import annotations

import json
import re
import signal
import struct
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
# The package may not be installed in the test venv, and test/ may become a package:
# make both the repository root and test/ importable either way.
for _path in (ROOT, ROOT / "test"):
    if str(_path) not in sys.path:
        sys.path.insert(0, str(_path))

from bag_helpers.fixtures import (  # noqa: E402,F401  (procs, ros_env: fixtures)
    decode_all,
    listener_args,
    procs,
    read_json_line,
    recorder_args,
    ros2_decoder_factory,
    ros_env,
    talker_args,
    wait_for,
)

from cst_ros import bag_cli as cli  # noqa: E402
from cst_ros.bag import reader, schema  # noqa: E402
from cst_ros.bag.writer import BagWriter, qos_profiles_to_yaml, yaml_dump  # noqa: E402

SHARE = Path(sys.prefix) / "share"
SEP = "\n" + "=" * 80 + "\n"


def _msg(pkg, name):
    return (SHARE / pkg / "msg" / f"{name}.msg").read_text()


# ----------------------------------------------------------------------------- schema


def _sections(text):
    """(label, fields) of each part of a ros2msg schema; fields as (type, name) from mcap_ros2."""
    from mcap_ros2._vendor.rosidl_adapter.parser import parse_message_string

    parts = text.split(SEP)
    labels = [None] + [p.split("\n", 1)[0] for p in parts[1:]]
    bodies = [parts[0]] + [p.split("\n", 1)[1] for p in parts[1:]]
    return [
        (label, [(str(f.type), f.name) for f in parse_message_string("pkg", "T", b).fields])
        for label, b in zip(labels, bodies)
    ]


def _msg_fields(pkg, name):
    from mcap_ros2._vendor.rosidl_adapter.parser import parse_message_string

    return [(str(f.type), f.name) for f in parse_message_string(pkg, name, _msg(pkg, name)).fields]


def test_schema_text_is_rosbag2_concatenation():
    # rosbag2's layout: the type, then each dependency once (depth first) after a line of
    # 80 '=' and 'MSG: pkg/Type', every part with the installed .msg file's fields
    # (rosbags' generate_msgdef writes the fields without the .msg comments).
    text = schema.message_definition("sensor_msgs/msg/JointState").text
    assert text.count(SEP) == 2
    got = _sections(text)
    assert [label for label, _ in got] == [
        None,
        "MSG: std_msgs/Header",
        "MSG: builtin_interfaces/Time",
    ]
    assert got[0][1] == _msg_fields("sensor_msgs", "JointState")
    assert got[1][1] == _msg_fields("std_msgs", "Header")
    assert got[2][1] == _msg_fields("builtin_interfaces", "Time")
    # Bare names resolve in the package context; dependencies of dependencies follow.
    multi = schema.message_definition("std_msgs/Float64MultiArray")
    assert multi.type_name == "std_msgs/msg/Float64MultiArray"
    parts = _sections(multi.text)
    assert [label for label, _ in parts] == [
        None,
        "MSG: std_msgs/MultiArrayLayout",
        "MSG: std_msgs/MultiArrayDimension",
    ]
    assert parts[0][1] == _msg_fields("std_msgs", "Float64MultiArray")
    assert parts[1][1] == _msg_fields("std_msgs", "MultiArrayLayout")
    assert parts[2][1] == _msg_fields("std_msgs", "MultiArrayDimension")
    # A dependency used by several fields appears once.
    imu = schema.schema_text("sensor_msgs/msg/Imu")
    assert imu.count("MSG: geometry_msgs/Vector3\n") == 1
    assert schema.message_definition("sensor_msgs/msg/Imu").encoding == "ros2msg"


def test_service_event_schema_follows_rosidl_members():
    text = schema.schema_text("std_srvs/srv/SetBool_Event")
    assert text.startswith(
        "service_msgs/ServiceEventInfo info\n"
        "std_srvs/SetBool_Request[<=1] request\n"
        "std_srvs/SetBool_Response[<=1] response\n"
    )
    assert "MSG: std_srvs/SetBool_Request\nbool data" in text
    assert "MSG: builtin_interfaces/Time\n" in text
    with pytest.raises(schema.SchemaError):
        schema.message_definition("no_such_pkg/msg/Nothing")
    with pytest.raises(schema.SchemaError):
        schema.message_definition("not a type")


def test_a_bad_interface_file_does_not_hide_the_others(tmp_path, monkeypatch):
    for name, text in (("Fine", "int32 x\nbad_pkg/Other o\n"), ("Other", "string s\n")):
        (tmp_path / "share/bad_pkg/msg").mkdir(parents=True, exist_ok=True)
        (tmp_path / f"share/bad_pkg/msg/{name}.msg").write_text(text)
    (tmp_path / "share/bad_pkg/msg/Broken.msg").write_text("int32[ x\n")
    (tmp_path / "share/bad_pkg/msg/Dangling.msg").write_text("no_pkg/Missing m\n")
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path))
    for cached in (schema.typestore, schema.message_definition):
        cached.cache_clear()
    try:
        fine = schema.message_definition("bad_pkg/msg/Fine")
        # (rosbags ends each part with one newline where rosbag2 leaves a blank line)
        assert fine.text == f"int32 x\nbad_pkg/Other o{SEP}MSG: bad_pkg/Other\nstring s\n"
        for broken in ("bad_pkg/msg/Broken", "bad_pkg/msg/Dangling"):
            with pytest.raises(schema.SchemaError, match=broken):
                schema.message_definition(broken)
        assert schema.message_definition("std_msgs/msg/String").text == "string data\n"
    finally:
        monkeypatch.undo()
        for cached in (schema.typestore, schema.message_definition):
            cached.cache_clear()


def test_every_installed_type_builds_a_decodable_schema_and_hash():
    from mcap_ros2._dynamic import generate_dynamic

    ros2_decoder_factory()  # accept _Event names
    checked = 0
    for description in sorted(SHARE.glob("*/*/*.json")):
        namespace = description.parent.name
        if namespace not in ("msg", "srv", "action"):
            continue
        doc = json.loads(description.read_text())
        hashes = {h["type_name"]: h["hash_string"] for h in doc["type_hashes"]}
        types = [
            doc["type_description_msg"]["type_description"],
            *doc["type_description_msg"]["referenced_type_descriptions"],
        ]
        interface = f"{description.parent.parent.name}/{namespace}/{description.stem}"
        for entry in types:
            name = entry["type_name"]
            if name == interface and namespace != "msg":
                continue  # the service/action itself is not a message
            definition = schema.message_definition(name)
            decoders = generate_dynamic(name, definition.text)
            assert name in decoders
            # Same members as rosidl's type description (empty messages get a dummy member).
            parsed = [f.name for f in _parse_fields(name, definition.text)]
            members = [f["name"] for f in entry["fields"]]
            assert parsed == members or members == ["structure_needs_at_least_one_member"]
            assert schema.type_hash(name) == hashes[name]
            checked += 1
    assert checked > 300


def _parse_fields(name, text):
    from mcap_ros2._vendor.rosidl_adapter.parser import parse_message_string

    first = text.split(SEP)[0]
    package, *_, short = name.split("/")
    return parse_message_string(package, short, first).fields


# ----------------------------------------------------------------------------- writer

QOS_LATCHED_RCLPY = """- history: keep_last
  depth: 1
  reliability: reliable
  durability: transient_local
  deadline:
    sec: 0
    nsec: 0
  lifespan:
    sec: 0
    nsec: 0
  liveliness: system_default
  liveliness_lease_duration:
    sec: 0
    nsec: 0
  avoid_ros_namespace_conventions: false"""


def _yaml_same(text, expected):
    """``text`` is block-style YAML holding exactly ``expected``, keys in the same order."""
    loaded = yaml.safe_load(text)
    assert loaded == expected

    def keys(value):
        if isinstance(value, dict):
            return [(k, keys(v)) for k, v in value.items()]
        if isinstance(value, list):
            return [keys(v) for v in value]
        return None

    assert keys(loaded) == keys(expected)  # rosbag2's key order
    assert "{" not in text.replace("{}", "")  # block style: no flow mappings


def test_yaml_dump_round_trips_what_rosbag2_reads():
    # PyYAML instead of a yaml-cpp look-alike: rosbag2 reads any valid YAML. What it reads
    # back must be what was meant: strings that look like booleans or numbers stay strings,
    # empty collections and null stay what they are, the keys keep their order.
    value = {"a": [], "b": {}, "c": "", "d": None, "e": "true", "f": [1, 2], "g": "0x1f"}
    _yaml_same(yaml_dump(value), value)
    nested = [{"k": {"x": 1}, "l": [{"m": "v"}]}]
    _yaml_same(yaml_dump(nested), nested)
    assert yaml.safe_load(yaml_dump([])) == []


def _write_sample_bag(path):
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from std_srvs.srv import SetBool

    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    with BagWriter(path, chunk_size=4096, custom_data={"run": "unit"}) as bag:
        bag.add_topic("/robot_description", "std_msgs/msg/String", [latched])
        bag.write(
            "/robot_description",
            "std_msgs/msg/String",
            serialize_message(String(data="<robot/>")),
            1_000,
            900,
        )
        for i in range(300):
            js = JointState(name=["a"], position=[float(i)])
            bag.write(
                "/joint_states",
                "sensor_msgs/msg/JointState",
                serialize_message(js),
                2_000 + i,
                1_990 + i,
            )
            bag.write(
                "/chatter",
                "std_msgs/msg/String",
                serialize_message(String(data=f"hello {i}")),
                2_000 + i,
            )
        event = SetBool.Event()
        event.info.event_type = event.info.REQUEST_RECEIVED
        event.request.append(SetBool.Request(data=True))
        bag.write(
            "/svc/_service_event", "std_srvs/srv/SetBool_Event", serialize_message(event), 5_000
        )
    return path


def test_writer_output_matches_rosbag2_mcap_storage(tmp_path):
    from mcap.reader import make_reader

    path = _write_sample_bag(tmp_path / "sample.mcap")
    with open(path, "rb") as handle:
        mcap = make_reader(handle)
        assert mcap.get_header().profile == "ros2"
        summary = mcap.get_summary()
        schemas = {s.name: s for s in summary.schemas.values()}
        assert set(schemas) == {
            "std_msgs/msg/String",
            "sensor_msgs/msg/JointState",
            "std_srvs/srv/SetBool_Event",
        }  # one schema per type
        assert {s.encoding for s in schemas.values()} == {"ros2msg"}
        channels = {c.topic: c for c in summary.channels.values()}
        for channel in channels.values():
            assert channel.message_encoding == "cdr"
            assert set(channel.metadata) == {"offered_qos_profiles", "topic_type_hash"}
            assert channel.metadata["topic_type_hash"] == schema.type_hash(
                schemas_by_id(summary)[channel.schema_id]
            )
        _yaml_same(
            channels["/robot_description"].metadata["offered_qos_profiles"],
            yaml.safe_load(QOS_LATCHED_RCLPY),
        )
        assert channels["/chatter"].metadata["offered_qos_profiles"] == "[]"
        stats = summary.statistics
        assert stats.message_count == 602
        assert stats.message_start_time == 1_000 and stats.message_end_time == 5_000
        assert stats.chunk_count > 1
        records = [m for m in mcap.iter_metadata() if m.name == "rosbag2"]
    assert len(records) == 1
    text = records[0].metadata["serialized_metadata"]
    meta = yaml.safe_load(text)
    assert list(meta)[:6] == [
        "version",
        "storage_identifier",
        "duration",
        "starting_time",
        "message_count",
        "topics_with_message_count",
    ]
    assert (meta["version"], meta["storage_identifier"], meta["message_count"]) == (9, "mcap", 602)
    assert meta["duration"] == {"nanoseconds": 4000}
    assert meta["starting_time"] == {"nanoseconds_since_epoch": 1000}
    assert meta["topics_with_message_count"][0]["topic_metadata"]["name"] == "/robot_description"
    assert list(meta)[-2:] == ["custom_data", "ros_distro"]
    assert meta["custom_data"] == {"run": "unit"} and meta["ros_distro"] == "jazzy"
    meta = yaml.safe_load(text)
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    assert topics["/chatter"]["message_count"] == 300
    assert topics["/robot_description"]["topic_metadata"][
        "offered_qos_profiles"
    ] == yaml.safe_load(QOS_LATCHED_RCLPY)
    assert meta["files"] == [
        {
            "path": "sample.mcap",
            "message_count": 602,
            "starting_time": {"nanoseconds_since_epoch": 1000},
            "duration": {"nanoseconds": 4000},
        }
    ]
    assert meta["relative_file_paths"] == ["sample.mcap"]
    assert meta["compression_format"] == "" and meta["compression_mode"] == ""

    decoded = decode_all(path)
    assert [d.data for _, d in decoded["/chatter"]] == [f"hello {i}" for i in range(300)]
    assert [list(d.position) for _, d in decoded["/joint_states"]][-1] == [299.0]
    message, event = decoded["/svc/_service_event"][0]
    assert event.request[0].data is True and event.response == []
    assert (message.log_time, message.publish_time) == (5_000, 5_000)
    first = decoded["/joint_states"][0][0]
    assert (first.log_time, first.publish_time, first.sequence) == (2_000, 1_990, 1)


def schemas_by_id(summary):
    return {sid: s.name for sid, s in summary.schemas.items()}


def test_qos_yaml_for_graph_profiles():
    from rclpy.duration import Duration
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        LivelinessPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )

    # What get_publishers_info_by_topic reports for a latched publisher (Fast DDS).
    profile = QoSProfile(
        depth=0,
        history=HistoryPolicy.UNKNOWN,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
        liveliness=LivelinessPolicy.AUTOMATIC,
        deadline=Duration(nanoseconds=2**63 - 1),
        lifespan=Duration(nanoseconds=2**63 - 1),
        liveliness_lease_duration=Duration(nanoseconds=2**63 - 1),
    )
    infinite = {"sec": 9223372036, "nsec": 854775807}
    _yaml_same(
        qos_profiles_to_yaml([profile]),
        [
            {
                "history": "unknown",
                "depth": 0,
                "reliability": "reliable",
                "durability": "transient_local",
                "deadline": infinite,
                "lifespan": infinite,
                "liveliness": "automatic",
                "liveliness_lease_duration": infinite,
                "avoid_ros_namespace_conventions": False,
            }
        ],
    )


# ----------------------------------------------------------------------------- reader


def test_info_and_iteration(tmp_path):
    path = _write_sample_bag(tmp_path / "sample.mcap")
    info = reader.bag_info(path)
    assert info["message_count"] == 602
    assert info["duration_ns"] == 4000
    assert info["services"] == ["/svc"]
    assert info["ros_distro"] == "jazzy"
    counts = {t["name"]: t["count"] for t in info["topics"]}
    assert counts == {
        "/chatter": 300,
        "/joint_states": 300,
        "/robot_description": 1,
        "/svc/_service_event": 1,
    }
    assert info["types"] == [
        "sensor_msgs/msg/JointState",
        "std_msgs/msg/String",
        "std_srvs/srv/SetBool_Event",
    ]
    latched = next(t for t in info["topics"] if t["name"] == "/robot_description")
    assert latched["offered_qos_profiles"][0]["durability"] == "transient_local"
    times = [m.log_time for m in reader.iter_raw(path)]
    assert times == sorted(times) and len(times) == 602
    assert sum(1 for _ in reader.iter_raw(path, ["/chatter"])) == 300
    assert "Topic: /chatter | Type: std_msgs/msg/String | Count: 300" in cli.format_info(info)


@pytest.mark.parametrize(
    "content, words",
    [
        (b"", "is empty (0 bytes)"),
        (b"PK\x03\x04 zip file", "is not an MCAP file"),
        (b"\x89MCA", "truncated inside the MCAP magic"),
    ],
)
def test_unreadable_files_give_clear_errors(tmp_path, content, words):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    for call in (
        reader.bag_info,
        reader.scan,
        lambda p: list(reader.iter_raw(p)),
        lambda p: reader.recover(p, tmp_path / "out.mcap"),
    ):
        with pytest.raises(reader.BagError, match=re.escape(words)):
            call(path)
    assert not (tmp_path / "out.mcap").exists()


def test_foreign_profile_and_missing_file(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "ros1.mcap"
    with open(path, "wb") as handle:
        writer = Writer(handle)
        writer.start(profile="ros1", library="someone-else")
        writer.finish()
    with pytest.raises(reader.BagError, match="profile 'ros1'.*not a ROS 2 bag"):
        reader.bag_info(path)
    with pytest.raises(reader.BagError, match="profile 'ros1'"):
        reader.recover(path, tmp_path / "x.mcap")
    with pytest.raises(reader.BagError, match="no such file"):
        reader.bag_info(tmp_path / "missing.mcap")
    with pytest.raises(reader.BagError, match="is a directory"):
        reader.bag_info(tmp_path)


def test_bag_without_statistics_is_counted_by_scanning(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "nostats.mcap"
    with open(path, "wb") as handle:
        writer = Writer(handle, use_statistics=False)
        writer.start(profile="ros2", library="another writer")
        schema_id = writer.register_schema("std_msgs/msg/String", "ros2msg", b"string data\n")
        channel = writer.register_channel("/a", "cdr", schema_id, {})
        for t in (0, 5, 3):
            writer.add_message(channel, t, b"\x00\x01\x00\x00\x02\x00\x00\x00a\x00", t)
        writer.finish()
    info = reader.bag_info(path)
    assert (info["message_count"], info["start_ns"], info["end_ns"]) == (3, 0, 5)
    assert info["topics"][0]["count"] == 3 and info["chunk_count"] == 1


def test_truncated_file_reports_what_is_recoverable_and_recovers(tmp_path):
    full = _write_sample_bag(tmp_path / "full.mcap")
    data = full.read_bytes()
    complete = reader.scan(full)
    assert complete.complete and complete.messages == 602
    header_cut = tmp_path / "header.mcap"
    header_cut.write_bytes(data[:30])  # inside the Header record
    with pytest.raises(reader.BagError, match="before its MCAP Header record"):
        reader.bag_info(header_cut)
    after_header = 8 + 9 + struct.unpack_from("<Q", data, 9)[0]
    for cut in (len(data) // 3, len(data) // 2, len(data) - 40, after_header + 5):
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(data[:cut])
        with pytest.raises(reader.TruncatedBagError) as caught:
            reader.bag_info(path)
        found = caught.value.scan
        assert f"{found.chunks} complete chunk(s) with {found.messages} message(s)" in str(
            caught.value
        )
        assert "`cst-ros bag recover " in str(caught.value)  # the command as typed
        assert found.messages <= 602
        out = tmp_path / f"fixed{cut}.mcap"
        report = reader.recover(path, out)
        assert report["truncated"] and report["messages"] == found.messages
        info = reader.bag_info(out)
        assert info["message_count"] == found.messages
        decoded = decode_all(out)
        assert sum(len(v) for v in decoded.values()) == found.messages
        # Every complete chunk survived: chatter is a prefix of what was written.
        chatter = [d.data for _, d in decoded.get("/chatter", [])]
        assert chatter == [f"hello {i}" for i in range(len(chatter))]
        raw = list(reader.iter_raw(path, allow_truncated=True))
        assert len(raw) == found.messages
    # Cutting in the middle loses at most the chunk being cut.
    half = reader.scan(tmp_path / f"cut{len(data) // 2}.mcap")
    assert half.messages > 0 and half.chunks > 0


def test_open_chunk_is_closed_after_flush_interval(tmp_path):
    # The one piece of writing that is ours: a chunk open for flush_interval is closed, so
    # what a killed recorder received more than that long ago is on disk.
    import time

    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    path = tmp_path / "slow.mcap"
    bag = BagWriter(path, flush_interval=0.05)
    data = serialize_message(String(data="slow"))
    bag.write("/slow", "std_msgs/msg/String", data, 1)
    assert not bag.flush_if_stale()  # just opened
    with pytest.raises(reader.TruncatedBagError, match="0 complete chunk"):
        reader.bag_info(path)
    time.sleep(0.06)
    assert bag.flush_if_stale() and not bag.flush_if_stale()
    found = reader.scan(path)
    assert (found.chunks, found.messages) == (1, 1) and not found.complete
    bag.write("/slow", "std_msgs/msg/String", data, 2)  # a message after the interval ...
    time.sleep(0.06)
    bag.write("/slow", "std_msgs/msg/String", data, 3)  # ... closes the chunk at the next one
    assert reader.scan(path).messages == 3
    bag.abort()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-10])
    found = reader.scan(cut)  # only the last chunk's message index is cut
    assert re.fullmatch(
        r"the last MESSAGE_INDEX record at byte \d+ is cut off \(28 of 38 bytes\)",
        found.stop_reason,
    )
    assert found.messages == 3


def _chunk_offsets(data):
    """Byte offsets of the Chunk records of an MCAP file's data section."""
    offsets, pos = [], 8
    while pos < len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:
            offsets.append(pos)
        if opcode == 0x0F:  # data end
            break
        pos += 9 + length
    return offsets


def test_corrupt_chunk_is_not_recovered(tmp_path):
    full = _write_sample_bag(tmp_path / "full.mcap")
    data = bytearray(full.read_bytes())
    # Damage the compressed bytes of the second chunk: its CRC/decompression must fail.
    offsets = _chunk_offsets(data)
    data[offsets[1] + 9 + 60 : offsets[1] + 9 + 80] = b"\xff" * 20
    del data[offsets[2] :]
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(data))
    result = reader.scan(path)
    assert result.chunks == 1 and "corrupt" in result.stop_reason
    report = reader.recover(path, tmp_path / "fixed.mcap")
    assert report["messages"] == result.messages


def test_recover_skips_a_corrupt_chunk_and_keeps_every_later_one(tmp_path, capsys):
    from mcap.records import Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    full = _write_sample_bag(tmp_path / "full.mcap")
    data = bytearray(full.read_bytes())
    offsets = _chunk_offsets(data)
    assert len(offsets) >= 4
    # the messages of the chunk that gets damaged, from the intact file
    records = StreamReader(open(full, "rb"), emit_chunks=True).records
    chunks = [r for r in records if type(r).__name__ == "Chunk"]
    in_second = sum(isinstance(x, Message) for x in breakup_chunk(chunks[1]))
    total = reader.scan(full).messages
    data[offsets[1] + 9 + 60 : offsets[1] + 9 + 124] = bytes(64)  # 64 bytes inside chunk 2
    path = tmp_path / "flipped.mcap"
    path.write_bytes(bytes(data))
    assert "corrupt" in reader.scan(path).stop_reason  # a plain scan stops there
    report = reader.recover(path, tmp_path / "fixed.mcap")
    assert [s["offset"] for s in report["skipped_chunks"]] == [offsets[1]]
    assert report["messages"] == total - in_second and report["chunks"] == len(chunks) - 1
    fixed = reader.scan(tmp_path / "fixed.mcap")
    assert fixed.complete and fixed.messages == total - in_second
    assert cli.main(["recover", str(path), str(tmp_path / "cli.mcap")]) == 0
    assert "skipped a corrupt chunk at byte" in capsys.readouterr().out


def test_info_says_it_did_not_check_the_crcs(tmp_path, capsys):
    assert cli.main(["info", str(_write_sample_bag(tmp_path / "b.mcap"))]) == 0
    assert "CRCs:              not checked" in capsys.readouterr().out


def test_cli_prints_errors_without_traceback(tmp_path, capsys):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    assert cli.main(["info", str(empty)]) == 1
    captured = capsys.readouterr()
    assert captured.err.startswith("cst-ros bag info: error: ") and "Traceback" not in captured.err
    sample = _write_sample_bag(tmp_path / "sample.mcap")
    assert cli.main(["info", str(sample), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["message_count"] == 602
    truncated = tmp_path / "trunc.mcap"
    truncated.write_bytes(sample.read_bytes()[: len(sample.read_bytes()) // 2])
    assert cli.main(["info", str(truncated)]) == 1
    assert "can be recovered" in capsys.readouterr().err
    assert cli.main(["recover", str(truncated), str(tmp_path / "ok.mcap")]) == 0
    assert "wrote" in capsys.readouterr().out
    assert cli.main(["recover", str(truncated), str(tmp_path / "ok.mcap")]) == 1
    assert "already exists" in capsys.readouterr().err


def test_player_schedule():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from cst_ros.bag.player import playback_qos, schedule

    stamps = (10**9, 2 * 10**9, 4 * 10**9)
    messages = [reader.RawMessage("/a", "t", b"", t, t, 0) for t in stamps]
    assert [due for due, _ in schedule(messages, rate=2.0, start=5.0)] == [5.0, 5.5, 6.5]
    with pytest.raises(ValueError):
        list(schedule(messages, rate=0))
    latched = playback_qos([{"reliability": "reliable", "durability": "transient_local"}] * 2)
    assert latched.durability == DurabilityPolicy.TRANSIENT_LOCAL and latched.depth == 2
    mixed = playback_qos(
        [
            {"reliability": "best_effort", "durability": "volatile"},
            {"reliability": "reliable", "durability": "volatile"},
        ]
    )
    assert mixed.reliability == ReliabilityPolicy.RELIABLE  # rosbag2's fallback default
    assert (
        playback_qos([{"reliability": "best_effort", "durability": "volatile"}]).reliability
        == ReliabilityPolicy.BEST_EFFORT
    )


# ----------------------------------------------------------------------------- ROS graph


@pytest.fixture(scope="module")
def recording(procs, tmp_path_factory):
    """Run talker and recorder processes; SIGINT the recorder; return (bag, sent)."""
    workdir = tmp_path_factory.mktemp("recording")
    bag = workdir / "run.mcap"
    talker = procs.start(
        talker_args(
            "--count", "60", "--late-count", "7", "--service-calls", "3", "--log-lines", "4"
        ),
        stdout=-1,
        stderr=open(workdir / "talker.log", "w"),
    )
    # The latched sample is published before any recorder exists.
    assert talker.stdout.readline().strip() == "LATCHED"
    recorder = procs.start(recorder_args(bag), log=workdir / "recorder.log")
    sent = read_json_line(talker, timeout=30)
    recorder.send_signal(signal.SIGINT)
    assert recorder.wait(timeout=20) == 0, (workdir / "recorder.log").read_text()
    return bag, sent, workdir / "recorder.log"


def test_recorder_records_everything_published(recording):
    bag, sent, _log = recording
    info = reader.bag_info(bag)  # SIGINT finished the file: summary and footer are there
    counts = {t["name"]: t["count"] for t in info["topics"]}
    for topic, count in sent.items():
        if topic == "/best_effort":
            assert 0 < counts[topic] <= count
        else:
            assert counts[topic] == count, topic
    assert "/rosout" in counts and "/parameter_events" in counts
    assert info["services"] == ["/bag_test/set_flag"]
    meta = info["rosbag2_metadata"]
    assert meta["version"] == 9 and meta["message_count"] == info["message_count"]
    assert {
        t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]
    } == counts


def test_recorded_messages_decode_with_mcap_ros2(recording):
    bag, sent, _log = recording
    decoded = decode_all(bag)
    assert set(decoded) >= set(sent)
    chatter = [d.data for _, d in decoded["/chatter"]]
    assert chatter == [f"hello {i}" for i in range(sent["/chatter"])]
    assert [d.data for _, d in decoded["/late_topic"]] == [f"late {i}" for i in range(7)]
    assert decoded["/robot_description"][0][1].data == '<robot name="bag_test"/>'
    joints = [d for _, d in decoded["/joint_states"]]
    assert list(joints[5].name) == ["cart", "pole"] and list(joints[5].effort) == [0.0, 5.0]
    assert decoded["/diagnostics"][-1][1].status[0].message == f"ok {sent['/chatter'] - 1}"
    events = [d for _, d in decoded["/bag_test/set_flag/_service_event"]]
    assert sorted(e.info.event_type for e in events) == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert {e.request[0].data for e in events if e.request} == {False, True}
    logs = [d.msg for _, d in decoded["/rosout"] if d.name == "bag_test_talker"]
    assert [line for line in logs if line.startswith("bag-test-marker")] == [
        f"bag-test-marker {i}" for i in range(4)
    ]
    for topic, items in decoded.items():
        for message, _ in items:
            # Send time from the publisher, receive time at the recorder, same clock.
            assert message.publish_time <= message.log_time + 5_000_000, topic


def _plain(value, fields=None):
    """A decoded message as nested dicts/lists (rosbags dataclasses and mcap_ros2 objects)."""
    import numpy as np

    if fields is not None and hasattr(value, "__msgtype__"):  # rosbags: fields, no constants
        names = [name for name, _ in fields[value.__msgtype__][1]]
        return {k: _plain(getattr(value, k), fields) for k in names}
    if hasattr(type(value), "__slots__") and not isinstance(value, (str, bytes)):
        return {k: _plain(getattr(value, k), fields) for k in type(value).__slots__}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(item, fields) for item in value]
    if isinstance(value, bytes):
        return list(value)
    return value.item() if isinstance(value, np.generic) else value


def _decode_with_rosbags(path):
    """Topic -> messages, decoded by rosbags from the bag's own schemas (its AnyReader).

    rosbags' ``deserialize_cdr`` refuses more than 3 bytes after the last field, and Fast
    DDS/rclpy CDR often carries up to 8 bytes of final alignment padding; the same generated
    deserializer is called directly and the padding checked here instead.
    """
    from rosbags.highlevel import AnyReader

    out = {}
    with AnyReader([Path(path)]) as bag:
        store = bag.typestore
        for connection, _time, raw in bag.messages():
            key = connection.msgtype  # rosbags names service types pkg/srv/msg/Name
            key = key if key in store.fielddefs else key.replace("/srv/", "/srv/msg/")
            msgdef = store.get_msgdef(key)
            message, end = msgdef.deserialize_cdr_le(raw[4:], 0, msgdef.cls, store)
            assert 0 <= len(raw) - 4 - end <= 8, (connection.topic, len(raw), end)
            out.setdefault(connection.topic, []).append(_plain(message, store.fielddefs))
    return out


def test_recorded_messages_decode_with_rosbags_as_with_mcap_ros2(recording, tmp_path):
    bag, sent, _log = recording
    fixed = tmp_path / "recovered.mcap"
    reader.recover(bag, fixed)  # a recovered bag is read the same way
    for path in (bag, fixed, _write_sample_bag(tmp_path / "sample.mcap")):
        with_mcap = {t: [_plain(d) for _, d in v] for t, v in decode_all(path).items()}
        with_rosbags = _decode_with_rosbags(path)
        assert with_rosbags == with_mcap
    assert len(with_rosbags["/chatter"]) == 300
    assert set(_decode_with_rosbags(bag)) >= set(sent)


def test_recorded_channels_carry_publisher_qos_and_graph_hash(recording):
    bag, _sent, log = recording
    topics = {t["name"]: t for t in reader.bag_info(bag)["topics"]}
    latched = topics["/robot_description"]["offered_qos_profiles"]
    assert [(q["reliability"], q["durability"]) for q in latched] == [
        ("reliable", "transient_local")
    ]
    assert topics["/chatter"]["offered_qos_profiles"][0]["durability"] == "volatile"
    assert topics["/best_effort"]["offered_qos_profiles"][0]["reliability"] == "best_effort"
    for topic in topics.values():
        assert topic["type_hash"] == schema.type_hash(topic["type"])
    text = log.read_text()
    assert (
        "Subscribed to /robot_description [std_msgs/msg/String] (reliable, transient_local" in text
    )
    assert "Subscribed to /late_topic" in text and "Stopped: " in text


def test_cli_info_on_recording(recording, capsys):
    bag, _sent, _log = recording
    assert cli.main(["info", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "Storage id:        mcap" in out
    assert "Service: /bag_test/set_flag | Type: std_srvs/srv/SetBool | Event Count: 12" in out


def test_player_republishes_with_recorded_qos(recording, procs):
    bag, sent, _log = recording
    n = sent["/chatter"]
    listener = procs.start(
        listener_args(
            "--expect",
            f"/chatter=std_msgs/msg/String={n}",
            "/robot_description=std_msgs/msg/String=1=latched",
            "/late_topic=std_msgs/msg/String=7",
            "--timeout",
            "20",
        ),
        stdout=-1,
    )
    assert listener.stdout.readline().strip() == "LISTENING"
    player = procs.start(
        [
            "-m",
            "cst_ros.bag_cli",
            "play",
            str(bag),
            "--rate",
            "4",
            "--topics",
            "/chatter",
            "/robot_description",
            "/late_topic",
            "--wait-for-subscribers",
            "15",
        ],
        stdout=-1,
        stderr=-1,
    )
    got = read_json_line(listener, timeout=30)
    out, err = player.communicate(timeout=30)
    assert player.returncode == 0, err
    assert got["/chatter"]["count"] == n
    assert (got["/chatter"]["first"], got["/chatter"]["last"]) == ("hello 0", f"hello {n - 1}")
    assert got["/late_topic"]["count"] == 7
    assert got["/robot_description"]["count"] == 1
    assert got["/robot_description"]["durability"] == ["TRANSIENT_LOCAL"]
    assert got["/chatter"]["durability"] == ["VOLATILE"]
    assert f"Done: published {n + 8} messages" in err


def test_kill_9_leaves_a_recoverable_file(procs, tmp_path):
    bag = tmp_path / "killed.mcap"
    recorder = procs.start(
        recorder_args(bag, "flush_interval:=0.2", "include:=^/chatter$"),
        log=tmp_path / "recorder.log",
    )
    talker = procs.start(talker_args("--only-chatter", "--count", "300"), stdout=-1)
    sent = read_json_line(talker, timeout=30)
    assert sent == {"/chatter": 300}

    def flushed():  # everything received reached the file (closed chunks only)
        try:
            return reader.scan(bag).messages >= 300
        except reader.BagError:
            return False

    wait_for(flushed, timeout=15, what="the recorder to flush its chunks")
    recorder.kill()  # SIGKILL: no handler runs, no summary is written
    recorder.wait(timeout=10)
    assert recorder.returncode == -signal.SIGKILL
    with pytest.raises(reader.TruncatedBagError, match="300 message"):
        reader.bag_info(bag)
    fixed = tmp_path / "fixed.mcap"
    report = reader.recover(bag, fixed)
    assert report["truncated"] and report["topics"] == {"/chatter": 300}
    assert reader.bag_info(fixed)["message_count"] == 300
    assert [d.data for _, d in decode_all(fixed)["/chatter"]] == [f"hello {i}" for i in range(300)]


def test_sigterm_finishes_an_idle_recording(procs, tmp_path):
    bag = tmp_path / "idle.mcap"
    recorder = procs.start(
        recorder_args(bag, "include:=^/nothing_here$"), log=tmp_path / "recorder.log"
    )
    wait_for(
        lambda: "Recording to" in (tmp_path / "recorder.log").read_text(),
        timeout=15,
        what="the recorder to start",
    )
    recorder.send_signal(signal.SIGTERM)
    assert recorder.wait(timeout=15) == 0
    info = reader.bag_info(bag)
    assert info["message_count"] == 0 and info["topics"] == []
    assert info["rosbag2_metadata"]["starting_time"]["nanoseconds_since_epoch"] == 2**63 - 1


@pytest.mark.parametrize("module", ["cst_ros.bag.recorder", "cst_ros.bag.player"])
def test_bad_ros_arguments_give_one_line_and_exit_code_1(module, ros_env, tmp_path):
    import subprocess

    args = ["--ros-args", "--bogus"] if module.endswith("recorder") else [str(tmp_path / "x")]
    if module.endswith("player"):  # a bag that exists, then arguments rcl refuses
        BagWriter(tmp_path / "x.mcap").close()
        args = [str(tmp_path / "x.mcap"), "--ros-args", "--bogus"]
    out = subprocess.run(
        [sys.executable, "-m", module, *args],
        capture_output=True,
        text=True,
        timeout=60,
        env=ros_env,
        cwd=ROOT,
    )
    assert out.returncode == 1, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot start: UnknownROSArgsError" in lines[0], out.stderr
