"""``hrn serve`` and ``hrn operate``: the subcommands of the live server."""

from __future__ import annotations

import argparse
import ctypes
import gc
import logging
import os
import sys
from pathlib import Path
from typing import Any


def add_commands(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``serve`` and ``operate`` to the ``hrn`` subcommands."""
    p = sub.add_parser(
        "serve",
        help="run the live server (REST, websocket, web pages)",
        description="Run the live server. Every option also has an environment variable; "
        "the experimenter token comes from HRN_TOKEN or is generated and printed.",
    )
    p.add_argument("--host", help="interface to listen on (HRN_HOST; default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (HRN_PORT; default 8000)")
    p.add_argument(
        "--scenarios",
        type=Path,
        metavar="DIR",
        help="writable folder for user scenarios (HRN_SCENARIOS; default "
        "~/.local/share/hrn-testbed/scenarios)",
    )
    p.add_argument(
        "--studies",
        type=Path,
        metavar="DIR",
        help="writable folder for user studies (HRN_STUDIES; default "
        "~/.local/share/hrn-testbed/studies)",
    )
    p.add_argument(
        "--db",
        type=Path,
        metavar="FILE",
        help="SQLite trial database (HRN_DB; default ~/.local/share/hrn-testbed/hrn.db)",
    )
    p.add_argument(
        "--shipped",
        type=Path,
        metavar="DIR",
        help="read-only folder of shipped scenarios (HRN_SHIPPED; default the repository's "
        "scenarios/)",
    )
    p.add_argument(
        "--public-url",
        metavar="URL",
        help="where browsers reach the server, e.g. https://lab.example/hrn: every link "
        "(participant_url...) is built on it (HRN_PUBLIC_URL; default: the request's Host "
        "when allowed, else the bind address)",
    )
    p.add_argument(
        "--allowed-host",
        dest="allowed_hosts",
        action="append",
        metavar="HOST",
        help="a host name whose Host header links may use and whose pages may open "
        "websockets, beside the bind address, localhost and 127.0.0.1 (repeatable; "
        "HRN_ALLOWED_HOSTS, comma-separated)",
    )
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="worker processes that step the trials (HRN_WORKERS; default one per core; "
        "0: every trial in the server's own process, for debugging)",
    )
    p.add_argument(
        "--max-trials",
        type=int,
        metavar="N",
        help="how many trials may run or be paused at once; starting one more answers 503 "
        "(HRN_MAX_TRIALS; default measured at start-up, see docs/server.md)",
    )
    p.add_argument(
        "--fanout",
        choices=("process", "loop"),
        help="who writes the observers' frames: the server's event loop (loop) or a fan-out "
        "process (process) (HRN_FANOUT; default process; docs/server.md, Fan-out process)",
    )
    p.add_argument("--log-level", default="info", help="uvicorn log level (default info)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser(
        "operate",
        help="drive a live trial with an operator model over the websocket",
        description="Join a trial as its participant, answer every frame with an operator "
        "model's command, and report the command-to-frame round trip. With a study "
        "session's link, walk the whole session as a participant would (consent, every "
        "step, each trial, the answers), marked scripted; one JSON line per step.",
    )
    p.add_argument(
        "url",
        help="the trial's participant_url (or its ws:// URL), or a study session's link "
        "(?session=ID&token=T): then the whole session is walked",
    )
    p.add_argument(
        "--operator",
        metavar="MODEL",
        help="operator model, e.g. proportional:gain=0.5,vmax=0.2 (default: for a trial "
        "proportional; for a session each condition's operator)",
    )
    p.add_argument(
        "--answers",
        metavar="FILE_OR_JSON",
        help="a session's questionnaire answers: a JSON object from item name to value, or "
        "a file holding one (default: every item at its midpoint)",
    )
    p.add_argument("--duration", type=float, help="give up after this many seconds")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=cmd_operate)


def log_to_console(level: str) -> None:
    """The testbed's own log (``server.*``: trials, drivers, runners) on stderr, formatted
    as uvicorn's, at uvicorn's ``--log-level`` (``trace`` counts as debug)."""
    from uvicorn.logging import DefaultFormatter

    handler = logging.StreamHandler()
    handler.setFormatter(DefaultFormatter("%(levelprefix)s %(name)s: %(message)s"))
    logger = logging.getLogger("server")
    logger.handlers = [handler]
    logger.propagate = False
    value = logging.getLevelName(level.upper())
    logger.setLevel(value if isinstance(value, int) else logging.DEBUG)


#: The niceness ``hrn serve`` asks for (where allowed): below other processes' 0.
SERVE_NICE = -15
#: The time slice ``hrn serve`` asks for (s; Linux 6.12 and later, whose EEVDF scheduler
#: takes a thread's requested slice, ``sched_attr.sched_runtime``; the default is 0.7 ms x
#: (1 + log2 of the cores)). A shorter slice gives the thread an earlier deadline, so that
#: when the event loop wakes for a frame it preempts whatever runs instead of waiting for
#: that task's slice to end. The kernel clamps it to 0.1-100 ms.
SERVE_SLICE = 300e-6

# sched_setattr(2) by machine (glibc has no wrapper), and the size of struct sched_attr
# (SCHED_ATTR_SIZE_VER1: with the utilisation clamps).
_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}
_SCHED_OTHER = 0


class _SchedAttr(ctypes.Structure):
    _fields_ = [
        ("size", ctypes.c_uint32),
        ("sched_policy", ctypes.c_uint32),
        ("sched_flags", ctypes.c_uint64),
        ("sched_nice", ctypes.c_int32),
        ("sched_priority", ctypes.c_uint32),
        ("sched_runtime", ctypes.c_uint64),
        ("sched_deadline", ctypes.c_uint64),
        ("sched_period", ctypes.c_uint64),
        ("sched_util_min", ctypes.c_uint32),
        ("sched_util_max", ctypes.c_uint32),
    ]


def ask_slice(seconds: float, nice: int) -> str | None:
    """Ask for a time slice of ``seconds`` for the calling thread (its later threads and
    child processes inherit it), keeping the ordinary policy at niceness ``nice``; None if
    granted, else why not."""
    number = _SCHED_SETATTR.get(os.uname().machine) if sys.platform == "linux" else None
    if number is None:
        return f"no sched_setattr on {sys.platform} {os.uname().machine}"
    attr = _SchedAttr(
        size=ctypes.sizeof(_SchedAttr),
        sched_policy=_SCHED_OTHER,
        sched_nice=nice,
        sched_runtime=round(seconds * 1e9),
    )
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.syscall(number, 0, ctypes.byref(attr), 0) != 0:
        return os.strerror(ctypes.get_errno())
    return None


def serve_first() -> str:
    """Raise this process's scheduling priority to ``SERVE_NICE`` with a ``SERVE_SLICE``
    time slice, where allowed (root or CAP_SYS_NICE), before any thread or worker starts
    (they inherit both). The event loop sends every trial's frames on the display's
    deadlines; at an ordinary priority, other work on the machine (a lab PC's own load,
    clients on the same host) delays it by whole time slices, and frames go late or are
    skipped (docs/server.md, *Capacity*). The runner threads' SCHED_FIFO
    (``server.runner.raise_priority``) stays above it. What it got, for the startup
    banner."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, SERVE_NICE)
    except (AttributeError, OSError) as exc:
        return f"ordinary priority (nice {SERVE_NICE} not allowed: {exc})"
    why = ask_slice(SERVE_SLICE, SERVE_NICE)
    got = f"{SERVE_SLICE * 1e3:g} ms slices" if why is None else f"default slices ({why})"
    return f"nice {SERVE_NICE}, {got} (the frames and the API before other work on this machine)"


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from server.api.app import create_app, halt_robots_soon
    from server.api.deps import Settings
    from server.api.readahead import ReadAhead

    class Server(uvicorn.Server):
        """uvicorn's server, except that the first SIGINT or SIGTERM zeroes every real
        robot at once, before the graceful shutdown waits for connections to close."""

        def handle_exit(self, sig: int, frame: Any) -> None:
            if not self.should_exit:
                halt_robots_soon(app)
            super().handle_exit(sig, frame)

    try:
        settings = Settings.from_env(
            host=args.host,
            port=args.port,
            scenarios=args.scenarios,
            studies=args.studies,
            db=args.db,
            shipped=args.shipped,
            public_url=args.public_url,
            allowed_hosts=tuple(args.allowed_hosts) if args.allowed_hosts else None,
            workers=args.workers,
            max_trials=args.max_trials,
            fanout=args.fanout,
            collector=True,
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # The runner threads need the GIL within a fraction of a tick: the default 5 ms switch
    # interval would let the event loop hold it for several 1 ms ticks when it is busy.
    sys.setswitchinterval(0.0005)
    priority = serve_first()
    log_to_console(args.log_level)
    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        ws=ReadAhead,  # uvicorn's websockets-sansio, one message read ahead
        # Deflate multiplies the broadcast cost by 3-4 with many clients (architecture.md).
        ws_per_message_deflate=False,
        log_level=args.log_level,
        lifespan="on",
    )
    server = Server(config)
    base = settings.link_base("http", None).rstrip("/")
    print(
        f"hrn serve: {base}  (database {settings.db}, user scenarios {settings.scenarios}, "
        f"user studies {settings.studies})\n"
        f"  experimenter page: {base}/experimenter?token={settings.token}\n"
        f"  API docs:          {base}/docs\n"
        f"  experimenter token (Authorization: Bearer ...): {settings.token}\n"
        f"  scheduling: {priority}",
        flush=True,
    )
    # Everything built so far (the modules, the app, its routes and models: most of the
    # process's objects) lives until the process ends: frozen, a full collection no longer
    # walks it. Walking it took 60-110 ms with 20 trials running: every trial's frames
    # stopped for that long (docs/server.md, *Capacity*).
    gc.freeze()
    server.run()
    return 0


def cmd_operate(args: argparse.Namespace) -> int:
    from server.client import main

    return main(args.url, args.operator, args.duration, args.json, args.answers)
