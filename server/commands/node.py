"""``bodycap node sim|replay|serial``: run an IMU node process (see ``clients.node``).

Parses options, opens one zenoh session (node role: connects to the server's endpoint by
default), runs the source until Ctrl-C/SIGTERM (or its end), and always closes the session.
This command module must never import the server runtime or ``api``.
"""

from __future__ import annotations

import argparse
import sys
import threading

from server.protocol import keys
from server.protocol import zenoh_config


def register(subparsers) -> None:
    node = subparsers.add_parser("node", help="run an IMU node: simulated suit, BROAD replay or serial device",
                                 description="Publish raw IMU samples over zenoh as a hardware node does.")
    sources = node.add_subparsers(dest="source", metavar="SOURCE", required=True)

    sim = sources.add_parser("sim", help="a simulated suit: one publisher and liveliness token per segment")
    sim.add_argument("--suit", default="demo", help="suit name (default 'demo')")
    sim.add_argument("--segments", action="append", default=None, metavar="NAME[,NAME…]",
                     help="segments to publish (repeatable or comma-separated; default every segment)")
    sim.add_argument("--preset", default="full_body", help="body model (default full_body)")
    sim.add_argument("--height", type=float, default=1.75, metavar="M")
    sim.add_argument("--motion", default="walk", help="walk | run | arm-swing | squat | still | cmj | drop-jump | rotation-table (default walk)")
    sim.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="sample rate (default 100)")
    sim.add_argument("--batch", type=int, default=1, metavar="N", help="samples per message (default 1)")
    sim.add_argument("--seed", type=int, default=0, help="simulation seed (mounting rotations, noise)")
    sim.add_argument("--n-pose-s", type=float, default=3.0, metavar="S",
                     help="seconds of still N-pose before the motion starts (default 3)")
    sim.add_argument("--no-noise", action="store_true", help="ideal sensors (no noise or bias)")
    sim.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    _common(sim)
    sim.set_defaults(func=_run_sim)

    rep = sources.add_parser("replay", help="publish a BROAD HDF5 trial as one segment")
    rep.add_argument("file", metavar="FILE", help="a BROAD trial (.hdf5)")
    rep.add_argument("--suit", default="broad", help="suit name (default 'broad')")
    rep.add_argument("--segment", default="forearm_r", help="segment name (default forearm_r)")
    rep.add_argument("--speed", type=float, default=1.0, help="playback speed factor (default 1)")
    rep.add_argument("--batch", type=int, default=1, metavar="N")
    rep.add_argument("--loop", action="store_true", help="start over at the end")
    _common(rep)
    rep.set_defaults(func=_run_replay)

    ser = sources.add_parser("serial", help="read CSV lines t_us,gx,gy,gz,ax,ay,az,mx,my,mz from a serial port")
    ser.add_argument("--port", required=True, metavar="DEVICE", help="serial device, e.g. /dev/ttyUSB0")
    ser.add_argument("--baud", type=int, default=115200)
    ser.add_argument("--suit", default="lab", help="suit name (default 'lab')")
    which = ser.add_mutually_exclusive_group(required=True)
    which.add_argument("--segment", help="segment this sensor is worn on (line protocol 1: t_us,gx,...)")
    which.add_argument("--segments", metavar="NAME[,NAME…]",
                       help="segments on this line (line protocol 2: segment,t_us,gx,...; docs/nodes.md)")
    ser.add_argument("--batch", type=int, default=1, metavar="N", help="samples per message (default 1)")
    _common(ser)
    ser.set_defaults(func=_run_serial)


def _common(p: argparse.ArgumentParser) -> None:
    zenoh_config.add_arguments(p)


def _stop_event() -> threading.Event:
    from server.commands.serve import install_stop_signals

    return install_stop_signals()


def _session(args):
    import zenoh

    return zenoh.open(zenoh_config.from_args(args, "node"))


def _segments(values: list[str] | None) -> list[str] | None:
    if not values:
        return None
    out = [s.strip() for v in values for s in v.split(",") if s.strip()]
    for s in out:
        keys.check_name(s, "segment")
    return out


def _run_sim(args) -> int:
    from clients.node.sim import run_sim

    try:
        keys.check_name(args.suit, "suit")
        segments = _segments(args.segments)
        zenoh_config.from_args(args, "node")
    except ValueError as err:
        print(f"bodycap node sim: {err}", file=sys.stderr)
        return 2
    stop = _stop_event()
    with _session(args) as session:
        try:
            sent = run_sim(session, args.suit, stop=stop, batch=args.batch, duration_s=args.duration,
                           preset=args.preset, segments=segments, motion=args.motion, rate_hz=args.rate,
                           seed=args.seed, n_pose_s=args.n_pose_s, noise=not args.no_noise,
                           height_m=args.height)
        except ValueError as err:
            print(f"bodycap node sim: {err}", file=sys.stderr)
            return 2
    print(f"bodycap node sim: {sent} samples per segment published", file=sys.stderr)
    return 0


def _run_replay(args) -> int:
    from clients.node.replay import load_trial, run_replay

    try:
        keys.check_name(args.suit, "suit")
        keys.check_name(args.segment, "segment")
        load_trial(args.file)  # fail before opening a session
        zenoh_config.from_args(args, "node")
    except ValueError as err:
        print(f"bodycap node replay: {err}", file=sys.stderr)
        return 2
    stop = _stop_event()
    with _session(args) as session:
        sent = run_replay(session, args.file, suit=args.suit, segment=args.segment, stop=stop,
                          speed=args.speed, batch=args.batch, loop=args.loop)
    print(f"bodycap node replay: {sent} samples published", file=sys.stderr)
    return 0


def _run_serial(args) -> int:
    try:
        from clients.node.serial_node import run_serial
    except ImportError as err:
        print(f"bodycap node serial: not available ({err})", file=sys.stderr)
        return 1
    try:
        keys.check_name(args.suit, "suit")
        multi = _segments([args.segments]) if args.segments else None
        if multi is not None and len(set(multi)) != len(multi):
            raise ValueError(f"duplicate segments in {args.segments!r}")
        if multi is None:
            keys.check_name(args.segment, "segment")
        zenoh_config.from_args(args, "node")
    except ValueError as err:
        print(f"bodycap node serial: {err}", file=sys.stderr)
        return 2
    stop = _stop_event()
    with _session(args) as session:
        try:
            if multi is not None:
                from clients.node.serial_node import run_serial_multi

                sent = run_serial_multi(session, args.port, suit=args.suit, segments=multi, stop=stop,
                                        baud=args.baud, batch=args.batch)
            else:
                sent = run_serial(session, args.port, suit=args.suit, segment=args.segment, stop=stop,
                                  baud=args.baud, batch=args.batch)
        except (OSError, ValueError) as err:
            print(f"bodycap node serial: {err}", file=sys.stderr)
            return 1
    print(f"bodycap node serial: {sent} samples published", file=sys.stderr)
    return 0
