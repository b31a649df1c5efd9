# Two commands on a fresh machine with Python 3.11: `make demo` and `make test`.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test check table1 speedup bench clean

$(STAMP): setup.py package.xml cst_ros/run.py
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e ".[ros,test,plot]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cst-ros launch mass_spring --drive 8 --plot --json runs/demo/result.json

table1: $(STAMP)
	$(VENV)/bin/cst-ros table1 --experiment all --seeds 10 --json runs/table1.json --plot runs/table1.png

speedup: $(STAMP)
	$(VENV)/bin/cst-ros speedup --experiment all --seeds 10 --json runs/speedup.json --plot runs/speedup.png

# pytest-xdist workers: most whole-graph tests wait (discovery, leases, stops), so three
# share two cores well; the tests of one shared graph run go to one worker (conftest.py)
TEST_WORKERS ?= 3

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q -n $(TEST_WORKERS) --dist worksteal --durations=25 test

# what `make check` leaves out: the tests that start whole node graphs as processes or the
# real ROS 2 CLI, those that wait out frozen clients, full servers or disks, and the Table 1
# golden rows (13 s; run it after a change to core/)
SLOW_TESTS := launch network bag_pipeline nodes node_inputs controller example_tasks ros2_launch \
	policy_export \
	ros2cli_smoke rpc_backpressure disk_full table1_golden

check: $(STAMP)
	$(VENV)/bin/python -m pytest -q -n $(TEST_WORKERS) --dist worksteal \
		$(foreach t,$(SLOW_TESTS),--ignore=test/test_$(t).py) test

bench: $(STAMP)
	# by hand: the launch soak (~7 min), the kill -9 rotation (~2 min), bench_hosts.py (root),
	# the real ros2 launch's stops (~5 min, needs the ros2 CLI: docs/ros2.md)
	for b in bench/bench_*.py; do \
		case $$b in *bench_launch_*|*bench_hosts*|*bench_ros2_launch_stop*) continue;; esac; \
		$(VENV)/bin/python $$b || exit 1; done

clean:
	rm -rf $(VENV) runs build *.egg-info
