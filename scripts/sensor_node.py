#!/usr/bin/env python3
"""A delaytrack sensor-node in Python: the reference external node (docs/write-a-node.md).

    delaytrack launch --external-node 3 --out out-launch &      # every role but sensor-node 3
    python3 scripts/sensor_node.py --node out-launch/node-3.json  # this program takes its ports

It reads everything from the launch's node file (`node-I.json`: the iceoryx2 config and prefix,
the services and how to open them, the payload layouts, its neighbours, delays, weights and
matrices), opens sensor I's ports through the official iceoryx2 Python bindings
(`pip install iceoryx2==0.10.0 numpy`), and runs the filter of docs/design.md section 3 one step
per beacon, publishing each estimate. It is written from docs/ alone. Every sum is taken in
the order docs/write-a-node.md gives, so its estimates are the reference filter's bit for bit.

Exit codes: 0 done, 2 bad node file (another interface version, a layout this node does not
know), 124 no progress for the launch's timeout, 125 the launcher is gone, 128 + signal when
stopped. `--fault ignore-delays` (uses every neighbour's newest estimate, stamp k - 1, as if
no link had a delay), `--fault die:K` (kills itself with SIGKILL after publishing step K) and
`--fault freeze:K` (stops, alive but silent, after publishing step K) make it a faulty node, for
the tests of the supervisor's score and of the launch's timeouts.
"""

import argparse
import ctypes
import json
import os
import signal
import sys
import time
from collections import deque

INTERFACE_VERSION = 1
HIST_BUCKETS = 1152
EXIT_BAD_INPUT = 2
EXIT_TIMEOUT = 124
EXIT_LAUNCHER_GONE = 125
# a wait is cut into slices of this many ms; after each the node looks at its inboxes anyway
POLL_SLICE_MS = 50


def mono_ns() -> int:
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


def header(third: str) -> list:
    """The fields every payload starts with: step @0, sender @8, `third` (kind or receiver) @12,
    seq @16, send_time_ns @24."""
    return [
        ("step", ctypes.c_uint64),
        ("sender", ctypes.c_uint32),
        (third, ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("send_time_ns", ctypes.c_uint64),
    ]


class Beacon(ctypes.Structure):
    """`delaytrack::Beacon`, the beacon's user header (48 bytes); the payload is a slice of f64."""

    _fields_ = header("kind") + [
        ("tick_time_ns", ctypes.c_uint64),
        ("n_sensors", ctypes.c_uint32),
        ("n_values", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "delaytrack::Beacon"


# numbers of a peer's message in an estimate and a link sample (unused by this node: zeros)
PEER_VALUES = 84


class Estimate(ctypes.Structure):
    """`delaytrack::Estimate` (784 bytes)."""

    _fields_ = header("receiver") + [
        ("xhat", ctypes.c_double * 6),
        ("fdi_statistic", ctypes.c_double),
        ("fdi_threshold", ctypes.c_double),
        ("degraded", ctypes.c_uint32),
        ("fdi", ctypes.c_uint32),
        ("round", ctypes.c_uint32),
        ("_pad", ctypes.c_uint32),
        ("peer", ctypes.c_double * PEER_VALUES),
    ]

    @staticmethod
    def type_name() -> str:
        return "delaytrack::Estimate"


class LinkSample(ctypes.Structure):
    """`delaytrack::LinkSample` (784 bytes)."""

    _fields_ = header("receiver") + [
        ("origin_send_time_ns", ctypes.c_uint64),
        ("due_time_ns", ctypes.c_uint64),
        ("tau", ctypes.c_uint64),
        ("xhat", ctypes.c_double * 6),
        ("degraded", ctypes.c_uint32),
        ("round", ctypes.c_uint32),
        ("peer", ctypes.c_double * PEER_VALUES),
    ]

    @staticmethod
    def type_name() -> str:
        return "delaytrack::LinkSample"


class Report(ctypes.Structure):
    """`delaytrack::Report` (9296 bytes): wait counters and a latency histogram."""

    _fields_ = header("kind") + [
        ("lost", ctypes.c_uint64),
        ("out_of_order", ctypes.c_uint64),
        ("recovered", ctypes.c_uint64),
        ("interrupted", ctypes.c_uint64),
        ("count", ctypes.c_uint64),
        ("max_ns", ctypes.c_uint64),
        ("hist", ctypes.c_uint64 * HIST_BUCKETS),
    ]

    @staticmethod
    def type_name() -> str:
        return "delaytrack::Report"


PAYLOADS = {c.type_name(): c for c in (Beacon, Estimate, LinkSample, Report)}


class Stop(Exception):
    """Ends the node with an exit code and a message."""

    def __init__(self, code: int, msg: str):
        super().__init__(msg)
        self.code = code


def check_layouts(nf: dict) -> None:
    """The node file's payload layouts must be this program's, field for field."""
    for lay in nf["payloads"]:
        c = PAYLOADS.get(lay["type_name"])
        if c is None:
            continue
        if (ctypes.sizeof(c), ctypes.alignment(c)) != (lay["size"], lay["align"]):
            raise Stop(EXIT_BAD_INPUT, f"{lay['type_name']}: the launch says {lay['size']} bytes, this node has {ctypes.sizeof(c)}")
        for f in lay["fields"]:
            have = getattr(c, f["name"], None)
            if have is None or have.offset != f["offset"]:
                raise Stop(EXIT_BAD_INPUT, f"{lay['type_name']}.{f['name']}: the launch puts it at byte {f['offset']}, this node does not")
    missing = set(PAYLOADS) - {lay["type_name"] for lay in nf["payloads"]}
    if missing:
        raise Stop(EXIT_BAD_INPUT, f"the node file lacks the layouts of {sorted(missing)}")


def load_node_file(path: str, timeout: float) -> dict:
    """The node file, waited for up to `timeout` s (the launcher writes it before it starts the
    other roles), with its interface version checked."""
    t0 = time.monotonic()
    while True:
        try:
            with open(path) as f:
                nf = json.load(f)
            break
        except FileNotFoundError:
            if time.monotonic() - t0 > timeout:
                raise Stop(EXIT_BAD_INPUT, f"{path}: no node file after {timeout} s (is the launch running with --external-node?)")
            time.sleep(0.05)
        except json.JSONDecodeError as e:
            # being written: read again
            if time.monotonic() - t0 > timeout:
                raise Stop(EXIT_BAD_INPUT, f"{path}: not a node file: {e}")
            time.sleep(0.05)
    version = nf.get("interface_version")
    if version != INTERFACE_VERSION:
        raise Stop(
            EXIT_BAD_INPUT,
            f"{path}: node interface version {version}, but this node speaks version {INTERFACE_VERSION}; refusing to misread it",
        )
    check_layouts(nf)
    return nf


class Histogram:
    """The log-linear latency histogram of a Report (ns; docs/deployment.md, "Payloads")."""

    def __init__(self):
        self.hist = [0] * HIST_BUCKETS
        self.count = 0
        self.max_ns = 0

    def record(self, ns: int) -> None:
        ns = max(0, ns)
        if ns < 64:
            b = ns
        else:
            e = ns.bit_length() - 1
            b = 64 + (e - 6) * 32 + ((ns >> (e - 5)) - 32)
        self.hist[min(b, HIST_BUCKETS - 1)] += 1
        self.count += 1
        self.max_ns = max(self.max_ns, ns)


class Filter:
    """One sensor's filter, eq. (12)-(13), with every sum in the order docs/write-a-node.md gives
    (element-wise numpy operations, each rounded once, as the Rust filter's)."""

    def __init__(self, f: dict, ignore_delays: bool):
        import numpy as np

        self.np = np
        self.F = np.array(f["f"], dtype=np.float64)
        self.w_self = float(f["self_weight"])
        self.xhat = np.array(f["xhat_0"], dtype=np.float64)
        self.xhat_0 = self.xhat.copy()
        self.nbrs = [n["sensor"] for n in f["neighbours"]]
        self.weights = [float(n["weight"]) for n in f["neighbours"]]
        # a node that ignores the delays uses stamp k - 1 compensated by F (tau = 0)
        self.taus = [0 if ignore_delays else n["tau"] for n in f["neighbours"]]
        self.phis = [self.F if ignore_delays else np.array(n["phi"], dtype=np.float64) for n in f["neighbours"]]
        self.H = np.array(f["h"], dtype=np.float64).reshape(len(self.nbrs), 6)
        self.KHt = np.array(f["kht_columns"], dtype=np.float64).reshape(len(self.nbrs), 6).T
        self.k = 1

    def matvec(self, M, x):
        """`M x`, each row summed over the columns in order."""
        y = M[:, 0] * x[0]
        for j in range(1, 6):
            y = y + M[:, j] * x[j]
        return y

    def stamp(self, l: int, k: int) -> int:
        """The stamp of neighbour `l`'s estimate that step `k` uses."""
        return k - 1 - self.taus[l]

    def step(self, y, xs):
        """Step `self.k` with the measurement `y` and the neighbour estimates `xs` (link order)."""
        np = self.np
        prior = self.matvec(self.F, self.xhat) * self.w_self
        for phi, x, w in zip(self.phis, xs, self.weights):
            prior = prior + self.matvec(phi, x) * w
        s = self.H[:, 0] * prior[0]
        for j in range(1, 6):
            s = s + self.H[:, j] * prior[j]
        e = np.asarray(y, dtype=np.float64) - s
        c = self.KHt[:, 0] * e[0]
        for l in range(1, len(self.nbrs)):
            c = c + self.KHt[:, l] * e[l]
        self.xhat = prior + c
        self.k += 1
        return self.xhat


def open_port(iox2, node, svc: dict, payload):
    """A (subscriber or publisher, listener or notifier) pair on the service `svc` of the node
    file, opened (or created) with exactly its settings."""
    name = iox2.ServiceName.new(svc["name"])
    t = iox2.Slice[payload] if svc["slice"] else payload
    b = node.service_builder(name).publish_subscribe(t)
    if svc["user_header_type"] != "()":
        b = b.user_header(PAYLOADS[svc["user_header_type"]])
    ps = (
        b.max_publishers(svc["max_publishers"])
        .max_subscribers(svc["max_subscribers"])
        .max_nodes(svc["max_nodes"])
        .history_size(svc["history_size"])
        .subscriber_max_buffer_size(svc["subscriber_max_buffer_size"])
        .subscriber_max_borrowed_samples(svc["subscriber_max_borrowed_samples"])
        .enable_safe_overflow(svc["safe_overflow"])
        .open_or_create()
    )
    ev = (
        node.service_builder(name)
        .event()
        .max_notifiers(svc["max_notifiers"])
        .max_listeners(svc["max_listeners"])
        .max_nodes(svc["max_nodes"])
        .open_or_create()
    )
    if svc["port"] == "subscribe":
        port = ps.subscriber_builder().buffer_size(svc["subscriber_max_buffer_size"]).create()
        return ps, ev, port, ev.listener_builder().create()
    port = ps.publisher_builder().backpressure_strategy(iox2.BackpressureStrategy.RetryUntilDelivered).create()
    return ps, ev, port, ev.notifier_builder().create()


class Node:
    """Sensor I of the launch: its inputs, its filter and its counters."""

    def __init__(self, nf: dict, fault: str):
        self.nf = nf
        self.id = nf["sensor"]
        self.a, self.z = nf["beacon_values"]
        self.filter = Filter(nf["filter"], fault == "ignore-delays")
        self.die_at = int(fault.split(":")[1]) if fault.startswith("die:") else None
        self.freeze_at = int(fault.split(":")[1]) if fault.startswith("freeze:") else None
        deg = len(self.filter.nbrs)
        self.beacons = deque()  # (step, y) of steps not yet run
        self.pending = [deque() for _ in range(deg)]  # (stamp, xhat) per neighbour, oldest first
        self.next_stamp = [1] * deg
        self.next_link_seq = [0] * deg
        self.next_beacon = 1
        self.next_beacon_seq = 0
        self.stop_at = None
        self.reported = False
        self.seq = 0
        self.h_beacon = Histogram()
        self.h_link = Histogram()

    def on_beacon(self, b: Beacon, values) -> bool:
        """A beacon; True on the exit beacon."""
        self.h_beacon.record(mono_ns() - b.send_time_ns)
        if b.seq != self.next_beacon_seq:
            raise Stop(1, f"sensor-node {self.id}: beacon seq {b.seq}, expected {self.next_beacon_seq}")
        self.next_beacon_seq += 1
        if b.kind == 0:
            if b.step != self.next_beacon:
                raise Stop(1, f"sensor-node {self.id}: beacon of step {b.step}, expected {self.next_beacon}")
            # the Python bindings 0.10 report the length of a slice sent from Rust in bytes, not
            # elements: the header's n_values is the length; the slice must hold at least that
            if b.n_sensors != self.nf["n_sensors"] or values.len() < b.n_values or self.z > b.n_values:
                raise Stop(
                    1,
                    f"sensor-node {self.id}: beacon of step {b.step} has {b.n_sensors} sensors and {values.len()} of "
                    f"{b.n_values} values, this sensor reads {self.a}..{self.z}; expected {self.nf['n_sensors']} sensors",
                )
            self.next_beacon += 1
            self.beacons.append((b.step, [values[r] for r in range(self.a, self.z)]))
        elif b.kind == 1:
            self.stop_at = b.step
        elif b.kind == 2:
            if not self.reported:
                raise Stop(1, f"sensor-node {self.id}: the supervisor sent exit before this node finished")
            return True
        else:
            raise Stop(1, f"sensor-node {self.id}: beacon of unknown kind {b.kind}")
        return False

    def on_link_sample(self, m: LinkSample) -> None:
        self.h_link.record(mono_ns() - m.send_time_ns)
        if m.sender not in self.filter.nbrs or m.receiver != self.id:
            raise Stop(1, f"sensor-node {self.id}: link sample from {m.sender} for {m.receiver}")
        l = self.filter.nbrs.index(m.sender)
        if m.step != self.next_stamp[l] or m.seq != self.next_link_seq[l]:
            raise Stop(1, f"sensor-node {self.id}: estimate of sensor {m.sender} stamped {m.step}, expected {self.next_stamp[l]}")
        self.next_stamp[l] += 1
        self.next_link_seq[l] += 1
        self.pending[l].append((m.step, list(m.xhat)))

    def inputs(self, k: int):
        """The neighbour estimates of step `k` in link order, or None while one is missing."""
        xs = []
        for l, q in enumerate(self.pending):
            s = self.filter.stamp(l, k)
            if s <= 0:
                xs.append(self.filter.xhat_0)
                continue
            while q and q[0][0] < s:
                q.popleft()
            if not q or q[0][0] != s:
                return None
            xs.append(q[0][1])
        return xs

    def step_ready(self, publisher) -> int:
        """Runs every step whose inputs are there; returns how many ran."""
        ran = 0
        while self.beacons and (self.stop_at is None or self.filter.k <= self.stop_at):
            k = self.filter.k
            if self.beacons[0][0] != k:
                raise Stop(1, f"sensor-node {self.id}: beacon of step {self.beacons[0][0]} at step {k}")
            xs = self.inputs(k)
            if xs is None:
                break
            _, y = self.beacons.popleft()
            x = self.filter.step(y, xs)
            e = Estimate(step=k, sender=self.id, receiver=self.nf["all_id"], seq=self.seq, send_time_ns=mono_ns())
            for a in range(6):
                e.xhat[a] = float(x[a])
            publisher.send_copy(e)
            self.seq += 1
            ran += 1
            if self.die_at is not None and k >= self.die_at:
                os.kill(os.getpid(), signal.SIGKILL)
            if self.freeze_at is not None and k >= self.freeze_at:
                while True:  # frozen: alive, holding its ports, silent (the test kills it)
                    time.sleep(3600)
        return ran

    def reports(self):
        """The two end-of-run reports, once the last step has run."""
        done = self.filter.k - 1
        if self.reported or self.stop_at is None or done < self.stop_at:
            return []
        self.reported = True
        out = []
        for kind, h in zip(self.nf["report_kinds"], (self.h_beacon, self.h_link)):
            r = Report(step=done, sender=self.id, kind=kind, seq=kind, send_time_ns=mono_ns(), count=h.count, max_ns=h.max_ns)
            for b, v in enumerate(h.hist):
                r.hist[b] = v
            out.append(r)
        return out

    def waiting_for(self) -> str:
        k = self.filter.k
        if self.reported:
            return "the supervisor's exit beacon"
        if not self.beacons:
            return f"the beacon of step {k} from the supervisor"
        for l in range(len(self.pending)):
            s = self.filter.stamp(l, k)
            if s > 0 and not any(st == s for st, _ in self.pending[l]):
                return f"the estimate of sensor {self.filter.nbrs[l]} stamped {s} from the link emulator, needed at step {k}"
        return f"inputs of step {k}"


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


def drain(listener) -> int:
    return len(listener.try_wait())


def run(nf: dict, fault: str) -> int:
    import iceoryx2 as iox2

    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    me = Node(nf, fault)
    role = f"sensor-node {me.id} (python)"
    config = iox2.config.from_file(iox2.FilePath.new(nf["iox_config"]))
    node = iox2.NodeBuilder.new().name(iox2.NodeName.new(nf["node_name"])).config(config).create(iox2.ServiceType.Ipc)
    # the four services, told apart by their payload: beacon (slice of f64), link, estimate, report
    kinds = {"f64": ("beacon", ctypes.c_double), "delaytrack::LinkSample": ("link", LinkSample)}
    kinds.update({"delaytrack::Estimate": ("estimate", Estimate), "delaytrack::Report": ("report", Report)})
    ports = {}
    for svc in nf["services"]:
        kind, payload = kinds[svc["payload_type"]]
        ports[kind] = open_port(iox2, node, svc, payload)
    beacon_sub, beacon_lis = ports["beacon"][2], ports["beacon"][3]
    link_sub, link_lis = ports["link"][2], ports["link"][3]
    est_pub, est_not = ports["estimate"][2], ports["estimate"][3]
    rep_pub, rep_not = ports["report"][2], ports["report"][3]
    ws = iox2.WaitSetBuilder.new().create(iox2.ServiceType.Ipc)
    guards = [ws.attach_notification(beacon_lis), ws.attach_notification(link_lis)]

    timeout = float(nf["timeout_s"])
    # until the first beacon the launch's own start-up timeout (the supervisor's) goes first
    limit = 2 * timeout + 1
    last_progress = time.monotonic()
    last_wait_end = time.monotonic()
    try:
        while True:
            noticed = drain(beacon_lis) + drain(link_lis)
            progressed = False
            while True:
                s = beacon_sub.receive()
                if s is None:
                    break
                head = Beacon.from_buffer_copy(s.user_header().contents)
                exit_now = me.on_beacon(head, s.payload())
                s.delete()
                progressed = True
                if exit_now:
                    return 0
            while True:
                s = link_sub.receive()
                if s is None:
                    break
                me.on_link_sample(LinkSample.from_buffer_copy(s.payload().contents))
                s.delete()
                progressed = True
            if me.step_ready(est_pub) > 0:
                est_not.notify()
            reports = me.reports()
            for r in reports:
                rep_pub.send_copy(r)
            if reports:
                rep_not.notify()
            now = time.monotonic()
            # a gap between two waits: this process itself was stopped, its peers did not stall
            if progressed or now - last_wait_end > 1.0:
                last_progress = now
            if progressed:
                limit = timeout
            if noticed or progressed:
                continue
            if now - last_progress > limit:
                print(f"{role}: timed out after {limit} s waiting for {me.waiting_for()}", file=sys.stderr)
                return EXIT_TIMEOUT
            if not alive(nf["launcher_pid"]):
                print(f"{role}: the launcher (pid {nf['launcher_pid']}) is gone; stopping", file=sys.stderr)
                return EXIT_LAUNCHER_GONE
            result = ws.wait_and_process_with_timeout(iox2.Duration.from_millis(POLL_SLICE_MS))
            last_wait_end = time.monotonic()
            r = result[1] if isinstance(result, tuple) else result
            if r == iox2.WaitSetRunResult.TerminationRequest:
                return 128 + signal.SIGTERM
            if r == iox2.WaitSetRunResult.Interrupt:
                return 128 + signal.SIGINT
    finally:
        del guards
        for p in ports.values():
            p[2].delete()
            p[3].delete()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--node", required=True, help="the launch's node file, OUT/node-I.json")
    ap.add_argument("--wait", type=float, default=30.0, help="wait this many seconds for the node file to appear")
    ap.add_argument("--fault", default="none", help="none | ignore-delays | die:K | freeze:K (a faulty node, for tests)")
    args = ap.parse_args()
    kind, _, at = args.fault.partition(":")
    if not (args.fault in ("none", "ignore-delays") or (kind in ("die", "freeze") and at.isdigit())):
        print(f"sensor_node.py: --fault {args.fault}: none, ignore-delays, die:K or freeze:K", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        import iceoryx2  # noqa: F401
        import numpy  # noqa: F401
    except ImportError as e:
        print(f"sensor_node.py: {e}: pip install iceoryx2==0.10.0 numpy", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        nf = load_node_file(args.node, args.wait)
        return run(nf, args.fault)
    except Stop as e:
        print(f"sensor_node.py: {e}", file=sys.stderr)
        return e.code


if __name__ == "__main__":
    sys.exit(main())
