#!/usr/bin/env python3
"""facetrack Python custom sink: prints the per-frame pose of a running pipeline.

What it subscribes to
---------------------
- ``facetrack/<run>/sink/final`` (default; ``--service`` or the launcher's
  ``--input final=SERVICE`` name another): an iceoryx2 publish-subscribe service (IPC)
  with payload ``facetrack::FinalStateMsg`` (below) and no user header. It is OPENED,
  never created, and no limit is demanded of it, so it opens whatever limits the Rust
  side chose; the sink takes one subscriber and one listener slot (the pipeline keeps one
  spare of each for an external subscriber).
- the event service of the same name, notified after every send: the sink sleeps in an
  iceoryx2 WaitSet until it fires (no polling).
- ``facetrack/<run>/control/shutdown`` (event): the run is ending; the sink drains what
  is still queued and exits 0. SIGINT/SIGTERM also end it cleanly (exit 0).

Payload layout (``#[repr(C)]``, 8-byte aligned, no implicit padding, 1256 bytes)::

    StateMsg (240 bytes):
      u64 run_id; u64 seq;
      f64 b[15];            rx, ry, rz (radians), tx, ty, tz, 9 animation parameters
      u32 status; u32 epoch;
      f64 residuals[3];     per-SFI RMS residuals
      u64 lineage[8];       CLOCK_MONOTONIC ns; slot 0 capture, 5 final, 6 sink
      u32 stage_iter; u32 _pad1;
    FinalStateMsg = StateMsg state; f32 vertices[113][2]; f64 shape_units[14]
                    (240 + 904 + 112 = 1256: the shape units the vertices were
                    projected with, NaN when lost)

Output
------
One stdout line per frame (every ``every``-th frame)::

    frame 12 tracked rx -1.23 ry 4.56 rz 0.10 deg t 0.012 -0.034 2.900

and at the end ``python-sink: N frames``. With ``out=PATH`` also one JSON line per frame
(non-finite numbers are written as null; ``latency_us`` is null unless lineage slots 0
and 6 are both set)::

    {"frame": 12, "status": "tracked", "pose": {"rx_deg": .., "ry_deg": .., "rz_deg": ..,
     "tx": .., "ty": .., "tz": ..}, "anim": [9 floats], "latency_us": 1234.5}

How to run
----------
As a pipeline stage, through the ``tools/python-sink`` wrapper named as the ``exec`` of
a stage with one input port ``(name: "final", direction: In, message: FinalState)``
linked from ``sink.final``. The launcher runs::

    python-sink --graph FILE --stage NAME --run RUNID --input final=SERVICE \\
                [--param out=states.jsonl] [--param every=10] [--param wait=5]

The sink writes ``ready`` on its control channel (the file descriptor the launcher
names in ``FACETRACK_CONTROL_FD``; on stdout when started by hand) once its subscriber
and listeners exist; every stdout line is the user's. Stand-alone, while a pipeline runs::

    python3 facetrack_sink.py --run 00c0ffee12345678 [--service NAME] [--out F] [--every N]

Params / options: ``out`` (path of the JSON-lines file), ``every`` (print every N-th
frame, default 1), ``wait`` (seconds to wait for the services to appear, default 5 when
launched with ``--graph``, else 0). Needs the ``iceoryx2`` Python package, version 0.10.x
(same wire format as the Rust crate 0.10.0): ``tools/setup-python``.

Exit codes: 0 clean end (shutdown event, SIGINT, SIGTERM); 1 runtime error (one line on
stderr: service missing, incompatible service, package missing, ...); 2 bad arguments.
"""

import argparse
import ctypes
import json
import math
import os
import re
import signal
import sys
import time

PROG = "python-sink"

# Wire status codes. They mirror facetrack's `pipeline::messages::status_code`
# (src/pipeline/messages.rs: Init 0, Tracked 1, Lost 2, Reacquired 3, Gt 4); keep both in
# step. An unknown code is printed raw.
STATUS_NAMES = {0: "init", 1: "tracked", 2: "lost", 3: "reacquired", 4: "gt", 5: "corrected"}

N_STATE = 15
N_SFI = 3
N_LINEAGE = 8
N_VERTICES = 113
LINEAGE_CAPTURE = 0
LINEAGE_FINAL = 5
LINEAGE_SINK = 6
TYPE_NAME = "facetrack::FinalStateMsg"
MSG_SIZE = 1256
RUN_RE = re.compile(r"^[0-9a-f]{16}$")
KNOWN_PARAMS = ("out", "every", "wait")


class StateMsg(ctypes.Structure):
    """`pipeline::messages::StateMsg` (240 bytes)."""

    _fields_ = [
        ("run_id", ctypes.c_uint64),
        ("seq", ctypes.c_uint64),
        ("b", ctypes.c_double * N_STATE),
        ("status", ctypes.c_uint32),
        ("epoch", ctypes.c_uint32),
        ("residuals", ctypes.c_double * N_SFI),
        ("lineage", ctypes.c_uint64 * N_LINEAGE),
        ("stage_iter", ctypes.c_uint32),
        ("_pad1", ctypes.c_uint32),
    ]


class FinalStateMsg(ctypes.Structure):
    """`pipeline::messages::FinalStateMsg` (1256 bytes)."""

    _fields_ = [
        ("state", StateMsg),
        ("vertices", (ctypes.c_float * 2) * N_VERTICES),
        ("shape_units", ctypes.c_double * 14),
    ]

    @staticmethod
    def type_name():
        # iceoryx2 (Python) takes the payload's type name from this method; it must equal
        # the Rust `#[type_name("facetrack::FinalStateMsg")]` or opening fails with
        # IncompatibleTypes.
        return TYPE_NAME


def check_layout():
    """The ctypes layout must be the Rust one byte for byte."""
    expected = {
        "run_id": 0, "seq": 8, "b": 16, "status": 136, "epoch": 140,
        "residuals": 144, "lineage": 168, "stage_iter": 232, "_pad1": 236,
    }
    got = {name: getattr(StateMsg, name).offset for name in expected}
    ok = (
        got == expected
        and ctypes.sizeof(StateMsg) == 240
        and ctypes.sizeof(FinalStateMsg) == MSG_SIZE
        and FinalStateMsg.vertices.offset == 240
        and FinalStateMsg.shape_units.offset == 1144
        and ctypes.alignment(FinalStateMsg) == 8
    )
    if not ok:
        raise SystemExit(
            f"{PROG}: internal error: ctypes layout of FinalStateMsg is not the Rust one "
            f"(size {ctypes.sizeof(FinalStateMsg)}, offsets {got})"
        )


class Fail(Exception):
    """A runtime error: one line on stderr, exit 1."""


class UsageError(Exception):
    """A bad argument: one line on stderr, exit 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message):
        raise UsageError(message)


def parse_args(argv):
    p = Parser(prog=PROG, add_help=True,
               description="Prints the per-frame pose of a running facetrack pipeline.")
    p.add_argument("--run", help="run id, 16 lowercase hex digits (default: $FACETRACK_RUN_ID)")
    p.add_argument("--service", help="the FinalState service (default: facetrack/<run>/sink/final)")
    p.add_argument("--graph", help="graph file (given by the launcher; not read)")
    p.add_argument("--stage", help="stage name (default: $FACETRACK_STAGE or python-sink)")
    p.add_argument("--input", action="append", default=[], metavar="PORT=SERVICE",
                   help="input port binding from the launcher; only port 'final'")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="stage parameter: out, every, wait")
    p.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                   help="the run's graph overrides (given by the launcher; not read)")
    p.add_argument("--trace", action="store_true",
                   help="the run keeps trace events (given by the launcher; not used)")
    p.add_argument("--out", help="also write one JSON line per frame to this file")
    p.add_argument("--every", help="print every N-th frame (default 1)")
    p.add_argument("--wait", help="seconds to wait for the services to appear")
    a = p.parse_args(argv)

    params = {}
    for kv in a.param:
        key, sep, value = kv.partition("=")
        if not sep or not key:
            raise UsageError(f"--param {kv!r}: expected key=value")
        if key not in KNOWN_PARAMS:
            raise UsageError(f"unknown param {key!r} (known: {', '.join(KNOWN_PARAMS)})")
        params[key] = value
    for key in KNOWN_PARAMS:  # explicit options win over --param
        if getattr(a, key) is not None:
            params[key] = getattr(a, key)

    run = a.run or os.environ.get("FACETRACK_RUN_ID")
    if not run:
        raise UsageError("no run id: pass --run RUNID or set FACETRACK_RUN_ID")
    if not RUN_RE.match(run):
        raise UsageError(f"run id {run!r}: expected 16 lowercase hex digits")
    stage = a.stage or os.environ.get("FACETRACK_STAGE") or "python-sink"

    service = a.service
    for binding in a.input:
        port, sep, name = binding.partition("=")
        if not sep or not name:
            raise UsageError(f"--input {binding!r}: expected PORT=SERVICE")
        if port != "final":
            raise UsageError(f"--input {binding!r}: this sink has one input port, 'final'")
        service = service or name
    service = service or f"facetrack/{run}/sink/final"

    try:
        every = int(params.get("every", "1"))
        if every < 1:
            raise ValueError
    except ValueError:
        raise UsageError(f"every={params['every']!r}: expected an integer >= 1") from None
    try:
        wait = float(params.get("wait", "5" if a.graph else "0"))
        if not wait >= 0:
            raise ValueError
    except ValueError:
        raise UsageError(f"wait={params['wait']!r}: expected seconds >= 0") from None

    return argparse.Namespace(run=run, run_id=int(run, 16), stage=stage, service=service,
                              shutdown=f"facetrack/{run}/control/shutdown",
                              out=params.get("out") or None, every=every, wait=wait)


def import_iceoryx2():
    try:
        import iceoryx2 as iox2
    except ImportError as e:
        raise Fail(
            f"the iceoryx2 Python package is not installed for {sys.executable} ({e}); "
            "run tools/setup-python (or: python3 -m pip install iceoryx2==0.10.0)"
        ) from None
    try:
        from importlib.metadata import version
        v = version("iceoryx2")
    except Exception:
        v = None
    if v is not None and not v.startswith("0.10."):
        raise Fail(
            f"iceoryx2 {v} is installed for {sys.executable}, but the pipeline speaks the "
            "iceoryx2 0.10 wire format (Rust crate 0.10.0); install iceoryx2==0.10.0 "
            "(tools/setup-python)"
        )
    return iox2


HINTS = {
    "DoesNotExist": "the pipeline must be running with run id {run}{waited} (the sink "
                    "opens the service, only the pipeline creates it)",
    "IncompatibleTypes": "the service's payload is not {type} of {size} bytes with no "
                         "user header: the publisher was built from another message layout",
    "IncompatibleMessagingPattern": "a service of that name exists with another messaging pattern",
    "ExceedsMaxNumberOfNodes": "the service's max_nodes is used up; raise max_nodes in "
                               "the pipeline limits",
    "InsufficientPermissions": "run the sink as the same user as the pipeline",
    "ServiceInCorruptedState": "a crashed run left it behind; restart the pipeline",
    "IsMarkedForDestruction": "the run is ending",
}


def describe(kind, name, err, a):
    reason = str(err) or type(err).__name__
    hint = HINTS.get(reason, "")
    if reason == "DoesNotExist":
        text = f"{kind} {name!r} does not exist"
    else:
        text = f"cannot open {kind} {name!r}: {reason}"
    if hint:
        waited = f"; waited {a.wait:g} s for it" if a.wait > 0 else ""
        text += "; " + hint.format(run=a.run, type=TYPE_NAME, size=MSG_SIZE, waited=waited)
    return text


def open_services(iox2, node, a):
    """Opens the FinalState service, its event service and the run's shutdown event,
    waiting up to `a.wait` seconds for each to appear (processes start in any order)."""
    deadline = time.monotonic() + a.wait

    def retry(kind, name, open_fn):
        while True:
            try:
                return open_fn()
            except (iox2.PublishSubscribeOpenError, iox2.EventOpenError) as e:
                reason = str(e)
                if reason in ("DoesNotExist", "HangsInCreation", "InternalFailure") \
                        and time.monotonic() < deadline:
                    time.sleep(0.05)  # start-up only: the pipeline is still coming up
                    continue
                raise Fail(describe(kind, name, e, a)) from None

    data_name = iox2.ServiceName.new(a.service)
    shutdown_name = iox2.ServiceName.new(a.shutdown)
    # No limits are set on purpose: an open with a limit demands *at least* that limit.
    # The data service first: a missing one is the error that names the user's service.
    service = retry("publish-subscribe service", a.service,
                    lambda: node.service_builder(data_name)
                    .publish_subscribe(FinalStateMsg).open())
    event = retry("event service", a.service,
                  lambda: node.service_builder(data_name).event().open())
    shutdown = retry("event service", a.shutdown,
                     lambda: node.service_builder(shutdown_name).event().open())
    return shutdown, service, event


def fixed(x, digits):
    """`x` with `digits` decimals, without the sign of a value that rounds to zero."""
    text = f"{x:.{digits}f}"
    if text.startswith("-") and float(text) == 0.0:
        text = text[1:]
    return text


def finite(x):
    return x if math.isfinite(x) else None


class Sink:
    def __init__(self, a, out_file):
        self.a = a
        self.out = out_file
        self.frames = 0
        self.missed = 0
        self.foreign = 0
        self.last_seq = None
        self.buf = FinalStateMsg()

    def handle(self, sample):
        # Copy the 1256 bytes out of shared memory and give the sample back at once.
        ctypes.memmove(ctypes.addressof(self.buf), sample.payload_ptr, MSG_SIZE)
        sample.delete()
        s = self.buf.state
        if s.run_id != self.a.run_id:
            self.foreign += 1
            return
        seq = s.seq
        if self.last_seq is not None and seq > self.last_seq + 1:
            self.missed += seq - self.last_seq - 1
        self.last_seq = seq
        b = list(s.b)
        name = STATUS_NAMES.get(s.status)
        if self.frames % self.a.every == 0:
            label = name if name is not None else f"status={s.status}"
            rx, ry, rz = (fixed(math.degrees(v), 2) for v in b[0:3])
            tx, ty, tz = (fixed(v, 3) for v in b[3:6])
            print(f"frame {seq} {label} rx {rx} ry {ry} rz {rz} deg t {tx} {ty} {tz}")
        self.frames += 1
        if self.out is not None:
            l0, l6 = s.lineage[LINEAGE_CAPTURE], s.lineage[LINEAGE_SINK]
            latency = (l6 - l0) / 1e3 if l0 and l6 else None
            rec = {
                "frame": seq,
                "status": name if name is not None else s.status,
                "pose": {
                    "rx_deg": finite(math.degrees(b[0])),
                    "ry_deg": finite(math.degrees(b[1])),
                    "rz_deg": finite(math.degrees(b[2])),
                    "tx": finite(b[3]), "ty": finite(b[4]), "tz": finite(b[5]),
                },
                "anim": [finite(v) for v in b[6:15]],
                "latency_us": latency,
            }
            self.out.write(json.dumps(rec, allow_nan=False) + "\n")

    def drain(self, subscriber):
        while True:
            sample = subscriber.receive()
            if sample is None:
                return
            self.handle(sample)


def say_ready():
    """Tells the launcher that the sink's ports exist: ``ready`` on the control channel
    (``FACETRACK_CONTROL_FD``, docs/pipeline.md), or on stdout when started by hand."""
    fd = os.environ.get("FACETRACK_CONTROL_FD")
    if fd is None:
        print("ready", flush=True)
        return
    try:
        os.write(int(fd), b"ready\n")
    except (ValueError, OSError) as e:
        raise Fail(f"FACETRACK_CONTROL_FD={fd!r}: cannot write the control channel: {e}") from None


def run(a):
    iox2 = import_iceoryx2()
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    check_layout()
    # As facetrack's `pipeline::ipc::default_config()`: the global config without the
    # implicit dead-node cleanup at node creation (the pipeline does it and reports it).
    config = iox2.config.global_config()
    config.global_cfg.node.cleanup_dead_nodes_on_creation = False
    node = iox2.NodeBuilder.new() \
        .name(iox2.NodeName.new(f"facetrack/{a.run}/{a.stage}")) \
        .config(config) \
        .create(iox2.ServiceType.Ipc)
    shutdown_service, service, event = open_services(iox2, node, a)

    cfg = service.static_config  # a property in the Python API
    try:
        # The buffer the service allows; history_size (1) samples published before this
        # subscriber existed are delivered when the publisher next sends/updates.
        subscriber = service.subscriber_builder() \
            .buffer_size(cfg.subscriber_max_buffer_size).create()
    except iox2.SubscriberCreateError as e:
        raise Fail(f"cannot subscribe to {a.service!r}: {e}; its max_subscribers="
                   f"{cfg.max_subscribers} are all in use (one spare is kept for an "
                   "external subscriber: is another custom sink already attached?)") from None
    try:
        listener = event.listener_builder().create()
    except iox2.ListenerCreateError as e:
        raise Fail(f"cannot listen on the event service {a.service!r}: {e}; its listener "
                   "slots are all in use (is another custom sink already attached?)") from None

    try:
        shutdown_listener = shutdown_service.listener_builder().create()
    except iox2.ListenerCreateError as e:
        raise Fail(f"cannot listen on {a.shutdown!r}: {e}; the shutdown event has no free "
                   "listener slot (max_nodes of the pipeline too small)") from None

    waitset = iox2.WaitSetBuilder.new().create(iox2.ServiceType.Ipc)
    data_guard = waitset.attach_notification(listener)
    shutdown_guard = waitset.attach_notification(shutdown_listener)

    out_file = None
    if a.out:
        try:
            d = os.path.dirname(a.out)
            if d:
                os.makedirs(d, exist_ok=True)
            out_file = open(a.out, "w", buffering=1, encoding="utf-8")
        except OSError as e:
            raise Fail(f"cannot write out={a.out!r}: {e.strerror}") from None

    sink = Sink(a, out_file)
    say_ready()
    try:
        while True:
            fired, result = waitset.wait_and_process()
            if result in (iox2.WaitSetRunResult.Interrupt,
                          iox2.WaitSetRunResult.TerminationRequest):
                break  # SIGINT / SIGTERM: a clean end
            ending = False
            for attachment in fired:
                if attachment.has_event_from(data_guard):
                    listener.try_wait()  # consume the notifications, or it fires again
                elif attachment.has_event_from(shutdown_guard):
                    shutdown_listener.try_wait()
                    ending = True
            sink.drain(subscriber)  # every queued sample, whatever woke us
            if ending:
                break  # the run ends: what was sent before the notification is drained
    finally:
        if out_file is not None:
            out_file.close()
    print(f"{PROG}: {sink.frames} frames", flush=True)
    if sink.missed:
        print(f"{PROG}: {sink.missed} frames missed (sequence gaps: the sink fell more "
              f"than {cfg.subscriber_max_buffer_size} samples behind)", file=sys.stderr)
    if sink.foreign:
        print(f"{PROG}: ignored {sink.foreign} samples of another run", file=sys.stderr)
    return 0


def main(argv=None):
    # Until iceoryx2's WaitSet takes over SIGINT/SIGTERM, end cleanly on them too.
    def on_signal(signum, frame):
        raise SystemExit(0)
    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    try:
        sys.stdout.reconfigure(line_buffering=True)
        a = parse_args(sys.argv[1:] if argv is None else argv)
        return run(a)
    except UsageError as e:
        print(f"{PROG}: {e} (see --help)", file=sys.stderr)
        return 2
    except Fail as e:
        print(f"{PROG}: {e}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # stdout closed by the reader: nothing left to tell anyone.
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        print(f"{PROG}: stdout was closed", file=sys.stderr)
        return 1
    except Exception as e:  # one clear line; the traceback with FACETRACK_DEBUG=1
        if os.environ.get("FACETRACK_DEBUG"):
            raise
        print(f"{PROG}: unexpected error: {type(e).__name__}: {e} "
              "(FACETRACK_DEBUG=1 shows the traceback)", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
