"""msg_docs/ against the wire protocol's topic table (cst_ros/ros/messages.py).

Every topic and service of the table has a page whose names as launched, type and QoS
are the table's, and msg_docs/README.md's index lists the same; every page belongs to a
table entry. (test_node_inputs.py checks the index and the table against a running graph.)
"""

import re
from pathlib import Path

import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not installed")

from cst_ros.launch.graph import LAUNCHABLE as GRAPH  # noqa: E402  (every process a launch may start)
from cst_ros.ros import messages  # noqa: E402

DOCS = Path(__file__).resolve().parents[1] / "msg_docs"


def page_rows(page):
    """The header table of a page: first column -> second column."""
    rows = {}
    for line in (DOCS / page).read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and len(cells) >= 2 and cells[0]:
            rows.setdefault(cells[0], "|".join(cells[1:]))
        elif rows and not line.startswith("|"):
            break
    return rows


def qos_key(text):
    """('latched', 1), ('latched', 'depth'), ('reliable', 100), ('rpc', None) from the start
    of a QoS cell ('publisher latched(depth): ...' names the publisher's)."""
    m = re.match(r"(?:publisher )?(latched|reliable|rpc|service)(?:\((\d+|[^)]*\)?)\))?", text)
    assert m, text
    kind, depth = m.groups()
    if depth is None:
        return kind, None
    return kind, int(depth) if depth.isdigit() else "depth"


def expansion_ok(topic, cell):
    """The words after 'latched(1):' say the same as the profile."""
    kind, depth = qos_key(topic.qos)
    want = ["RELIABLE", "TRANSIENT_LOCAL" if kind == "latched" else "VOLATILE"]
    want.append("KEEP_ALL" if kind == "rpc" else f"KEEP_LAST {depth}")
    return all(w in cell for w in want), want


TOPIC_PAGES = [t for t in messages.TOPICS if not t.page.startswith("README.md")]


@pytest.mark.parametrize("topic", TOPIC_PAGES, ids=lambda t: t.name)
def test_every_table_entry_has_a_matching_page(topic):
    assert (DOCS / topic.page).is_file(), f"{topic.name}: no page msg_docs/{topic.page}"
    rows = page_rows(topic.page)
    names_cell = rows.get("Names as launched") or rows.get("Name as launched")
    assert names_cell, f"{topic.page}: no 'Name(s) as launched' row"
    assert re.findall(r"`([^`]*)`", names_cell) == messages.launched_names(topic, GRAPH), (
        f"{topic.page}: names as launched differ from the table"
    )
    assert topic.name in rows["Name in the code"], f"{topic.page}: {topic.name} not named"
    assert rows["Type"].startswith(f"`{topic.type}`"), f"{topic.page}: type is not {topic.type}"
    if topic.is_service:
        assert "QoS" not in rows
        return
    assert qos_key(rows["QoS"]) == qos_key(topic.qos), f"{topic.page}: QoS {rows['QoS'][:40]}"
    if qos_key(topic.qos)[1] != "depth":
        ok, want = expansion_ok(topic, rows["QoS"])
        assert ok, f"{topic.page}: QoS cell should say {want}: {rows['QoS'][:80]}"
    if topic.subscriber_qos:
        assert f"latched({qos_key(topic.subscriber_qos)[1]})" in rows["QoS"]


def test_every_page_belongs_to_a_table_entry():
    pages = {p.name for p in DOCS.glob("*.md")} - {"README.md", "bags.md"}
    assert pages == {t.page for t in TOPIC_PAGES}


def index_rows():
    text = (DOCS / "README.md").read_text()
    index = text.split("## Index", 1)[1].split("\n\n", 2)[2].split("\n\n", 1)[0]
    for row in index.splitlines()[2:]:
        yield [c.strip() for c in row.strip("|").split("|")]


def test_the_index_lists_the_table():
    table = {}
    for topic in messages.TOPICS:
        for name in messages.launched_names(topic, GRAPH):
            table[name] = topic
    seen = set()
    for cells in index_rows():
        if "<service>" in cells[0]:
            assert qos_key(cells[2]) == qos_key(messages.SERVICE_EVENT.qos)
            continue
        names = re.findall(r"`(/[^`]*)`", cells[0])
        (kind,) = re.findall(r"`([\w/]+)`", cells[1])
        for name in names:
            assert name in table, f"index row {name}: not in the topic table"
            topic = table[name]
            assert kind == topic.type, name
            assert qos_key(cells[2]) == qos_key(topic.qos), (name, cells[2])
            page = [
                ("README.md" if p.startswith("#") else "") + p
                for p in re.findall(r"\]\(([^)]*)\)", cells[4])
            ]
            assert page == [topic.page], (name, page)
            seen.add(name)
    assert seen == set(table), f"not in the index: {sorted(set(table) - seen)}"


def test_profiles_follow_the_table():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy

    for topic in messages.TOPICS:
        if topic.is_service:
            continue
        kind, depth = qos_key(topic.qos)
        p = topic.profile(7 if depth == "depth" else None)
        latched = DurabilityPolicy.TRANSIENT_LOCAL
        assert (p.durability == latched) == (kind == "latched"), topic.name
        if kind == "rpc":
            assert p.history == HistoryPolicy.KEEP_ALL
        else:
            assert p.depth == (7 if depth == "depth" else depth), topic.name
    assert messages.TRANSITIONS.profile(subscriber=True).depth == 1000
    with pytest.raises(ValueError, match="depth must be given"):
        messages.TRANSITIONS.profile()


def test_one_rule_for_untagged_batches():
    import numpy as np

    from cst_ros.nodes.common import TransitionBuffer

    buffer = TransitionBuffer("source", 100)
    for first, n in ((None, 2), (0, 3), (None, 1), (3, 2)):
        buffer.add(np.full((n, 1), n), first)
    assert buffer.count == 8
    # tagged in row order first, then the untagged in arrival order
    np.testing.assert_array_equal(buffer.rows()[:, 0], [3, 3, 3, 2, 2, 2, 2, 1])
    gap = TransitionBuffer("source", 100)  # a gap at row 0: only the untagged rows count
    for first, n in ((None, 2), (None, 1), (3, 2)):
        gap.add(np.full((n, 1), n), first)
    assert gap.count == 3
