"""`cst-ros launch`: the whole transfer pipeline as separate node processes.

Starts, on an isolated ROS domain (discovery limited to this host):
  /source/simulator   /source/fvi (mode source: pi1*)
  /target/simulator   /target/fvi_transfer   /target/fvi_no_transfer
  /mapper             /transfer
then waits for source FVI -> chi -> pi_tr -> target FVI with and without transfer, prints
the result table and stops every process (also on Ctrl-C).
"""
import argparse
import json
import os
import signal
import sys
import threading
import time

from cst_ros.bag_evaluate import experiment_message_data
from cst_ros.core.config import EXPERIMENTS, config_path

# (process name, module, namespace, node name, extra parameters)
GRAPH = [
    ("source_simulator", "simulator_node", "/source", "simulator", {"role": "source"}),
    ("target_simulator", "simulator_node", "/target", "simulator", {"role": "target"}),
    ("mapper", "mapper_node", "/", "mapper", {}),
    ("source_fvi", "fvi_node", "/source", "fvi", {"mode": "source"}),
    ("transfer", "transfer_node", "/", "transfer", {}),
    ("fvi_transfer", "fvi_node", "/target", "fvi_transfer", {"mode": "transfer"}),
    ("fvi_no_transfer", "fvi_node", "/target", "fvi_no_transfer", {"mode": "no_transfer"}),
]
# with recording, these wait for the recorder: their ~/publish_transitions or ~/run starts them
_GATED = {"source_simulator": "/source/simulator/publish_transitions",
          "target_simulator": "/target/simulator/publish_transitions",
          "source_fvi": "/source/fvi/run", "fvi_no_transfer": "/target/fvi_no_transfer/run"}
RESULTS = {"source": "/source/fvi/result", "transfer": "/target/fvi_transfer/result",
           "no_transfer": "/target/fvi_no_transfer/result"}
DIAGNOSTICS = {"chi": "/chi/diagnostics", "pi_tr": "/pi_tr/diagnostics"}


def node_command(module, namespace, name, params_file, params):
    """The command line of one node: what `ros2 run cst_ros <module> --ros-args ...` runs."""
    cmd = [sys.executable, "-m", f"cst_ros.nodes.{module}", "--ros-args",
           "-r", f"__ns:={namespace}", "-r", f"__node:={name}", "--params-file", params_file]
    for k, v in params.items():
        cmd += ["-p", f"{k}:={v}"]
    return cmd


def parse_args(argv):
    p = argparse.ArgumentParser(prog="cst-ros launch", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("experiment", nargs="?", default="mass_spring",
                   help=f"one of {', '.join(EXPERIMENTS)} or a parameter file (default mass_spring)")
    p.add_argument("--samples", type=int, help="n target samples (default: the file's 'samples')")
    p.add_argument("--seed", type=int, help="seed (default: the file's 'seed')")
    p.add_argument("--domain-id", type=int,
                   help="ROS_DOMAIN_ID (default: $ROS_DOMAIN_ID if set, else a free random one)")
    p.add_argument("--timeout", type=float, default=300.0, help="give up after this many seconds")
    p.add_argument("--json", metavar="PATH", help="write the results as JSON")
    p.add_argument("--name", help="run name: the bag is runs/<name>/<name>.mcap "
                                  "(default <experiment>_<date>-<time>)")
    p.add_argument("--no-record", action="store_true", help="do not record a bag")
    p.add_argument("--quiet", action="store_true", help="do not echo the nodes' log lines")
    a = p.parse_args(argv)
    if a.samples is not None and a.samples < 1:
        p.error("--samples must be >= 1")
    if a.seed is not None and not 0 <= a.seed < 2**31:
        p.error("--seed must be in [0, 2^31)")
    if a.domain_id is not None and not 0 <= a.domain_id <= 232:
        p.error("--domain-id must be in [0, 232]")
    try:
        a.params_file = os.path.abspath(config_path(a.experiment))
    except ValueError as exc:
        p.error(str(exc))
    return a


class _Monitor:
    """Collects the latched results and diagnostics of the run in this process and
    publishes the run's parameters, latched, on /cst_ros/experiment (for bag evaluate)."""

    def __init__(self, experiment_json):
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import String

        from cst_ros.nodes.common import latched_qos
        from cst_ros.ros.background import BackgroundNode

        self.background = BackgroundNode("_cst_launch_monitor")
        self.node = self.background.node
        self.results, self.diagnostics = {}, {}
        self.changed = threading.Event()
        for key, topic in RESULTS.items():
            self.node.create_subscription(String, topic, lambda m, k=key: self._on_result(k, m),
                                          latched_qos())
        for key, topic in DIAGNOSTICS.items():
            self.node.create_subscription(DiagnosticArray, topic,
                                          lambda m, k=key: self._on_diag(k, m), latched_qos())
        self.experiment_pub = self.node.create_publisher(String, "/cst_ros/experiment",
                                                         latched_qos())
        self.experiment_pub.publish(String(data=experiment_json))

    def wait_recorded(self, timeout, recorder="bag_recorder"):
        """Wait until the recorder subscribes to every published topic; the ones it misses."""
        deadline = time.monotonic() + timeout
        while True:
            missing = [t for t, _ in self.node.get_topic_names_and_types()
                       if self.node.count_publishers(t) and recorder not in
                       {i.node_name for i in self.node.get_subscriptions_info_by_topic(t)}]
            if not missing or time.monotonic() > deadline:
                return missing
            time.sleep(0.05)  # rclpy offers no graph-change wait; the recorder polls at 0.1 s

    def start_run(self, timeout=30.0):
        """Call the gated nodes' start services (std_srvs/Trigger)."""
        from std_srvs.srv import Trigger
        for name in _GATED.values():
            client = self.node.create_client(Trigger, name)
            if not client.wait_for_service(timeout_sec=timeout):
                raise RuntimeError(f"service {name} did not appear within {timeout:g} s")
            done = threading.Event()
            future = client.call_async(Trigger.Request())
            future.add_done_callback(lambda _f: done.set())
            if not done.wait(timeout) or not future.result().success:
                raise RuntimeError(f"{name} did not start: "
                                   f"{future.result().message if future.done() else 'no reply'}")

    def _on_result(self, key, msg):
        self.results[key] = json.loads(msg.data)
        self.changed.set()

    def _on_diag(self, key, msg):
        if msg.status:
            self.diagnostics[key] = {kv.key: kv.value for kv in msg.status[0].values}
        self.changed.set()

    def close(self):
        self.background.close()


def format_results(results, diagnostics, experiment, n, seed):
    src = results.get("source", {})
    lines = [f"\n{experiment}: seed {seed}, n = {n} target samples",
             f"pi1* (source FVI): final-state reward {src.get('source_final_reward', float('nan')):.3f}, "
             f"{src.get('source_iterations', '-')} outer iterations, "
             f"{src.get('source_seconds', float('nan')):.2f} s",
             f"chi: matched fraction {diagnostics.get('chi', {}).get('matched_fraction', '-')}; "
             f"pi_tr: accepted fraction {diagnostics.get('pi_tr', {}).get('accepted_fraction', '-')}",
             f"{'arm':<12} | {'reward A1':>10} | {'reward A4':>10} | {'per-step A1':>11} | "
             f"{'A4 iter':>7} | {'A4 s':>7}"]
    for arm in ("no_transfer", "transfer"):
        r = results.get(arm, {})
        if "error" in r:
            lines.append(f"{arm:<12} | failed: {r['error']}")
            continue
        lines.append(f"{arm:<12} | {r.get('fixed_final_reward', float('nan')):>10.3f} | "
                     f"{r.get('alg4_final_reward', float('nan')):>10.3f} | "
                     f"{r.get('fixed_mean_reward', float('nan')):>11.3f} | "
                     f"{r.get('alg4_iterations', '-'):>7} | {r.get('alg4_seconds', float('nan')):>7.2f}")
    return "\n".join(lines)


def _start_graph(args, launcher, recorder, bag, n, seed):
    """Start the recorder (if any), the monitor and every node; returns the monitor."""
    if recorder is not None:
        recorder.start("bag_recorder", [sys.executable, "-m", "cst_ros.nodes.bag_recorder",
                                        "--ros-args", "-p", f"output:={bag}"])
        recorder.wait_for_graph(nodes=["/bag_recorder"], timeout=30)
    monitor = _Monitor(experiment_message_data(args.params_file, {"samples": n, "seed": seed}))
    gated = recorder is not None
    for proc, module, ns, node, extra in GRAPH:
        if gated and proc in _GATED:
            extra = {**extra, "autostart": False}
        launcher.start(proc, node_command(module, ns, node, args.params_file,
                                          {**extra, "samples": n, "seed": seed}))
    if gated:
        # the recorder discovers topics some time after they appear (DDS discovery, up to
        # seconds here): start the work only once it subscribed to all of them, so the
        # bag holds the run's volatile traffic (RPC requests/replies) too
        launcher.wait_for_graph(nodes=[f"{ns.rstrip('/')}/{node}" for _, _, ns, node, _ in GRAPH],
                                timeout=60)
        missing = monitor.wait_recorded(timeout=30)
        if missing:
            print(f"cst-ros launch: the recorder is not subscribed to {missing} yet; "
                  f"their first messages may be missing from the bag", file=sys.stderr)
        monitor.start_run()
    return monitor


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from cst_ros.core.config import load_parameters
    from cst_ros.ros.launcher import Launcher

    file_params = load_parameters(args.params_file)
    n = args.samples or file_params.get("samples", 1000)
    seed = file_params.get("seed", 0) if args.seed is None else args.seed
    out = open(os.devnull, "w") if args.quiet else sys.stdout
    launcher = Launcher(domain_id=args.domain_id, output=out)
    # the recorder has a launcher of its own so that it is stopped after the nodes
    recorder = None if args.no_record else Launcher(domain_id=launcher.domain_id, output=out)
    name = args.name or time.strftime(f"{os.path.splitext(os.path.basename(args.experiment))[0]}"
                                      f"_%Y_%m_%d-%H_%M_%S")
    bag = os.path.abspath(os.path.join("runs", name, f"{name}.mcap"))
    # this process's monitor node must join the same isolated domain
    os.environ.update({k: v for k, v in launcher.env.items() if k.startswith("ROS_")})
    print(f"cst-ros launch {args.experiment}: ROS_DOMAIN_ID={launcher.domain_id}, "
          f"discovery {launcher.env.get('ROS_AUTOMATIC_DISCOVERY_RANGE')}, n={n}, seed={seed}",
          flush=True)
    t0 = time.perf_counter()
    monitor = None
    code = 1
    if recorder is not None and os.path.exists(bag):
        print(f"cst-ros launch: error: {bag} exists; choose another --name", file=sys.stderr)
        return 2
    try:
        try:
            monitor = _start_graph(args, launcher, recorder, bag, n, seed)
        except (RuntimeError, TimeoutError) as exc:  # a node died, a start failed: one line
            print(f"cst-ros launch: error: {exc}", file=sys.stderr)
            return 1
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: (stop.set(), monitor.changed.set()))
        deadline = time.monotonic() + args.timeout
        while not stop.is_set():
            if all(k in monitor.results for k in ("transfer", "no_transfer")):
                code = 0
                break
            dead = {k: c for k, c in launcher.returncodes().items() if c is not None}
            if dead:
                print(f"cst-ros launch: node process(es) exited early: {dead}", file=sys.stderr)
                break
            if time.monotonic() > deadline:
                print(f"cst-ros launch: timed out after {args.timeout:g} s; have results "
                      f"{sorted(monitor.results)}", file=sys.stderr)
                break
            monitor.changed.wait(0.5)
            monitor.changed.clear()
        if stop.is_set():
            print("cst-ros launch: interrupted, stopping the nodes", file=sys.stderr)
            code = 130
    except KeyboardInterrupt:
        print("cst-ros launch: interrupted while starting, stopping the nodes", file=sys.stderr)
        code = 130
    finally:
        launcher.stop()
        launcher.close()
        if monitor is not None:
            monitor.close()
        if recorder is not None:
            recorder.stop()
            recorder.close()
    if monitor is not None and code == 0:
        print(format_results(monitor.results, monitor.diagnostics, args.experiment, n, seed))
        print(f"\npipeline wall time: {time.perf_counter() - t0:.1f} s "
              f"({len(GRAPH)} node processes, all stopped)")
        if recorder is not None:
            print(f"bag: {bag}  (cst-ros bag info / evaluate {os.path.relpath(bag)})")
        if args.json:
            os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
            with open(args.json, "w") as f:
                json.dump({"experiment": args.experiment, "samples": n, "seed": seed,
                           "results": monitor.results, "diagnostics": monitor.diagnostics}, f,
                          indent=1)
    return code
