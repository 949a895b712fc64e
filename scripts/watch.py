#!/usr/bin/env python3
"""Prints the live monitor samples of a running delaytrack launch as JSON lines.

    python3 scripts/watch.py --out out-launch       # the launch writing into out-launch/
    python3 scripts/watch.py --out out-launch --max-samples 100 --timeout 30

Needs the official iceoryx2 Python bindings (`pip install iceoryx2==0.10.0`). It reads the
launch's effective iceoryx2 config from `<out>/config/iceoryx2.toml` (it carries the launch's
prefix, which changes with every launch) and subscribes to `delaytrack/monitor`, a service with
safe overflow: a slow or stopped reader loses its oldest samples and never slows the run.

One JSON object per sample: `kind` ("step" or "end"), `step`, `seq`, `steps`, `mode`,
`elapsed_s`, `mse`, `truth`, `xhat` (one 6-vector per sensor), `sq_err`, the counters and the hop
latency percentiles (the layout: user header `delaytrack::Monitor`, payload a slice of
`delaytrack::MonitorSensor`, one per sensor, whatever the number of sensors; see the README). The script ends after
the `end` sample, after `--max-samples`, when the launch is gone, or after `--timeout` seconds
without a sample (exit 1 if it received nothing by then); past the monitor's observer slots it
says "observer limit (8) reached" (exit 1).
"""

import argparse
import ctypes
import json
import os
import sys
import time


class Monitor(ctypes.Structure):
    """`delaytrack::Monitor`, the user header (240 bytes, 8-byte aligned; README, "Payloads")."""

    _fields_ = [
        ("step", ctypes.c_uint64),
        ("sender", ctypes.c_uint32),
        ("kind", ctypes.c_uint32),
        ("seq", ctypes.c_uint64),
        ("send_time_ns", ctypes.c_uint64),
        ("n_sensors", ctypes.c_uint32),
        ("mode", ctypes.c_uint32),
        ("steps", ctypes.c_uint64),
        ("period_ns", ctypes.c_uint64),
        ("elapsed_s", ctypes.c_double),
        ("mse", ctypes.c_double),
        ("ticks_late", ctypes.c_uint64),
        ("lost", ctypes.c_uint64),
        ("out_of_order", ctypes.c_uint64),
        ("recovered", ctypes.c_uint64),
        ("interrupted", ctypes.c_uint64),
        ("hop_count", ctypes.c_uint64),
        ("hop_p50_us", ctypes.c_double),
        ("hop_p99_us", ctypes.c_double),
        ("hop_max_us", ctypes.c_double),
        ("lateness_p99_us", ctypes.c_double),
        ("lateness_max_us", ctypes.c_double),
        ("truth", ctypes.c_double * 6),
        ("external_sensor", ctypes.c_uint32),
        ("external_bit_identical", ctypes.c_uint32),
        ("external_max_deviation", ctypes.c_double),
        ("external_first_deviating_step", ctypes.c_uint64),
        ("external_step_p99_us", ctypes.c_double),
    ]

    @staticmethod
    def type_name() -> str:
        return "delaytrack::Monitor"


class MonitorSensor(ctypes.Structure):
    """`delaytrack::MonitorSensor`, one sensor's entry of the slice payload (64 bytes)."""

    _fields_ = [
        ("xhat", ctypes.c_double * 6),
        ("sq_err", ctypes.c_double),
        ("fdi", ctypes.c_uint32),
        ("_pad", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "delaytrack::MonitorSensor"


assert ctypes.sizeof(Monitor) == 240, ctypes.sizeof(Monitor)
# Monitor.external_sensor when no sensor-node of the run is external
NO_EXTERNAL = 0xFFFFFFFF
assert ctypes.sizeof(MonitorSensor) == 64, ctypes.sizeof(MonitorSensor)


def as_dict(m: Monitor, sensors) -> dict:
    n = min(m.n_sensors, sensors.len())
    return {
        "kind": "step" if m.kind == 0 else "end",
        "step": m.step,
        "seq": m.seq,
        "steps": m.steps,
        "mode": "lockstep" if m.mode == 0 else "realtime",
        "period_ms": m.period_ns / 1e6,
        "elapsed_s": m.elapsed_s,
        "mse": m.mse,
        "truth": list(m.truth),
        "xhat": [list(sensors[i].xhat) for i in range(n)],
        "sq_err": [sensors[i].sq_err for i in range(n)],
        "fdi": [{0: "off", 1: "clear", 2: "isolated"}.get(sensors[i].fdi, "off") for i in range(n)],
        "ticks_late": m.ticks_late,
        "lost": m.lost,
        "out_of_order": m.out_of_order,
        "recovered_wakeups": m.recovered,
        "interrupted_waits": m.interrupted,
        "hop_us": {"count": m.hop_count, "p50": m.hop_p50_us, "p99": m.hop_p99_us, "max": m.hop_max_us},
        "release_lateness_us": {"p99": m.lateness_p99_us, "max": m.lateness_max_us},
        "external": None
        if m.external_sensor == NO_EXTERNAL
        else {
            "sensor": m.external_sensor,
            "bit_identical": bool(m.external_bit_identical),
            "max_deviation": m.external_max_deviation,
            "first_deviating_step": m.external_first_deviating_step or None,
            "step_p99_us": m.external_step_p99_us,
        },
    }


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
        return True
    except ProcessLookupError:
        return False
    except PermissionError:
        return True


# the monitor service's observer slots (MONITOR_SUBSCRIBERS in lib/deploy/services.rs), named
# when the service itself cannot be opened for want of a node slot
MONITOR_SLOTS = 8


def prop(obj, name):
    """`obj.name`, called if the bindings make it a method."""
    v = getattr(obj, name)
    return v() if callable(v) else v


def slots_taken(e: Exception) -> bool:
    """Whether `e` says the monitor service has no observer slot left."""
    return any(v in repr(e) for v in ("ExceedsMaxSupportedSubscribers", "ExceedsMaxSupportedListeners", "ExceedsMaxNumberOfNodes"))


def find_launch(args, launch_json: str, cfg_path: str):
    """The running launch of `launch.json` (its launcher alive, its shared memory there), or an
    exit code when there is none within `--timeout` seconds."""
    t0 = time.monotonic()
    while True:
        try:
            with open(launch_json) as f:
                launch = json.load(f)
            # attach only to a launch whose launcher runs and whose shared memory exists: an
            # observer must never be the one to create it
            mgmt = [f for f in os.listdir("/dev/shm") if f.startswith(launch["prefix"]) and f.endswith(".global_mgmt")]
            if launch["status"] == "running" and os.path.exists(cfg_path) and alive(launch["launcher_pid"]) and mgmt:
                return launch
            if launch["status"] != "running" and time.monotonic() > t0 + 2:
                print(f"watch.py: the launch in {args.out} is not running (status {launch['status']})", file=sys.stderr)
                return 1
        except (FileNotFoundError, json.JSONDecodeError, KeyError):
            pass
        if time.monotonic() > t0 + args.timeout:
            print(f"watch.py: no running launch in {args.out} after {args.timeout} s", file=sys.stderr)
            return 1
        time.sleep(0.05)


def open_monitor(iox2, node, launch, timeout: float):
    """The monitor's subscriber and listener. The launcher says "running" once its processes are
    started, a moment before the supervisor has created the monitor's publish-subscribe and event
    services: both are retried while the launcher runs, for at most `timeout` seconds. Returns
    an exit code instead when they cannot be had."""
    name = iox2.ServiceName.new("delaytrack/monitor")
    t0 = time.monotonic()
    service = subscriber = None
    while True:
        try:
            if service is None:
                builder = node.service_builder(name).publish_subscribe(iox2.Slice[MonitorSensor]).user_header(Monitor)
                service = builder.open()
            if subscriber is None:
                subscriber = service.subscriber_builder().create()
            listener = node.service_builder(name).event().open().listener_builder().create()
            return service, subscriber, listener
        except Exception as e:  # the bindings raise PublishSubscribeOpenError, EventOpenError, ...
            if slots_taken(e):
                limit = prop(prop(service, "static_config"), "max_subscribers") if service is not None else MONITOR_SLOTS
                print(
                    f"watch.py: observer limit ({limit}) reached: {limit} observers are attached to this launch; "
                    "try again when one ends",
                    file=sys.stderr,
                )
                return 1
            if time.monotonic() > t0 + timeout or not alive(launch["launcher_pid"]):
                print(f"watch.py: cannot open delaytrack/monitor: {e!r}", file=sys.stderr)
                return 1
            time.sleep(0.02)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="the launch's output folder")
    ap.add_argument("--max-samples", type=int, default=0, help="stop after this many samples (0: no limit)")
    ap.add_argument(
        "--timeout",
        type=float,
        default=60.0,
        help="give up after this many seconds without a sample (or without a running launch to attach to)",
    )
    args = ap.parse_args()

    try:
        import iceoryx2 as iox2
    except ImportError:
        print("watch.py: the iceoryx2 Python bindings are missing: pip install iceoryx2==0.10.0", file=sys.stderr)
        return 2

    launch_json = os.path.join(args.out, "launch.json")
    cfg_path = os.path.join(os.path.abspath(args.out), "config", "iceoryx2.toml")
    launch = find_launch(args, launch_json, cfg_path)
    if isinstance(launch, int):
        return launch

    # iceoryx2's own log: errors only (its warnings after a launch ends are no news), unless
    # IOX2_LOG_LEVEL says otherwise
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    config = iox2.config.from_file(iox2.FilePath.new(cfg_path))
    node = iox2.NodeBuilder.new().name(iox2.NodeName.new("watch.py")).config(config).create(iox2.ServiceType.Ipc)
    opened = open_monitor(iox2, node, launch, args.timeout)
    if isinstance(opened, int):
        return opened
    _service, subscriber, listener = opened
    print(json.dumps({"attached": launch["prefix"], "pid": os.getpid()}), flush=True)

    got = 0
    last_seq = None
    lost_to_overflow = 0
    last_sample = time.monotonic()
    try:
        # until the end sample, --max-samples, the launcher's end, or --timeout s without a sample
        while time.monotonic() - last_sample < args.timeout:
            listener.timed_wait(iox2.Duration.from_millis(100))
            while True:
                sample = subscriber.receive()
                if sample is None:
                    break
                last_sample = time.monotonic()
                m = sample.user_header().contents
                d = as_dict(m, sample.payload())
                if last_seq is not None and m.seq > last_seq + 1:
                    lost_to_overflow += m.seq - last_seq - 1
                last_seq = m.seq
                d["lost_to_overflow"] = lost_to_overflow
                print(json.dumps(d), flush=True)
                got += 1
                end = m.kind == 1
                sample.delete()
                if end or (args.max_samples and got >= args.max_samples):
                    return 0
            if not alive(launch["launcher_pid"]):
                print("watch.py: the launch has ended", file=sys.stderr)
                return 0 if got else 1
    finally:
        subscriber.delete()
        listener.delete()
    print(f"watch.py: no sample for {args.timeout} s ({got} samples in all); giving up", file=sys.stderr)
    return 0 if got else 1


if __name__ == "__main__":
    sys.exit(main())
