"""The paper's Table 1 numbers stay what they were: `cst-ros table1 --seeds 2` row by row.

``data/table1_seeds2.json`` holds, for every row of that command at the commit it names,
a SHA-256 digest of every field that is not a timing (no 'seconds' in its name) and the
headline rewards in clear, so a failure says which row moved and by how much.  It was
written once, before the core learned transition rewards and terminal states (user
tasks, gymnasium), which must leave the paper's four systems bit for bit as they were.
"""

import hashlib
import json
import os

from cst_ros import table1

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "table1_seeds2.json")


def test_table1_rows_with_two_seeds_equal_the_recorded_ones(tmp_path, capsys, monkeypatch):
    # the reference controllers (issue 19) add fields the digests do not cover: a coarse
    # one does (the real mass grid takes ~45 s and 3 GB on a cold cache)
    import common_helpers

    common_helpers.small_reference(monkeypatch, tmp_path)
    with open(DATA, encoding="utf-8") as f:
        golden = json.load(f)
    out = tmp_path / "t.json"
    assert table1.main(["--experiment", "all", "--seeds", "2", "--quiet", "--json", str(out)]) == 0
    capsys.readouterr()
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == len(golden["rows"])
    moved = []
    for row, want in zip(rows, golden["rows"]):
        label = tuple(row[k] for k in ("experiment", "seed", "samples", "arm"))
        assert label == tuple(want[k] for k in ("experiment", "seed", "samples", "arm"))
        keys = golden["keys_by_arm"][row["arm"]]
        digest = hashlib.sha256(
            json.dumps({k: row[k] for k in keys}, sort_keys=True).encode()
        ).hexdigest()
        if digest != want["sha256"]:
            moved.append(
                f"{label}: " + ", ".join(f"{k} {want[k]} -> {row[k]}" for k in want if k in row)
            )
    assert not moved, "\n".join(moved)
