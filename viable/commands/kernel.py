"""`viable kernel build|check|show`: build a viability kernel for a map, verify one, draw one."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from shared.vehicle_model import MAX_SPEED
from viable.commands.common import (Parser, add_map_argument, emit_json, finite_float, float_arg, load_map,
                                    map_name, non_negative_float, positive_float, positive_int, progress, speed_arg,
                                    track_source, writable_file)


def speeds_arg(text: str) -> tuple[float, ...]:
    """`--speeds 2,3.5,5`: distinct speed levels in m/s, ascending, each in (0, MAX_SPEED]."""
    levels = tuple(speed_arg(part.strip()) for part in text.split(","))
    if list(levels) != sorted(set(levels)):
        raise argparse.ArgumentTypeError(f"must be distinct speeds in ascending order, got {text!r}")
    return levels


def build_params(args):
    """The kernel parameters the build flags ask for: a fixed-speed kernel (`--speed`, or
    one `--speeds` level: today's kernel, bit for bit) or a racing one (`--race`, or two or
    more `--speeds` levels), each flag not given taking that kind's default."""
    from kernels.params import KernelParams
    from shared.errors import InputError

    racing = args.race or (args.speeds is not None and len(args.speeds) > 1)
    if racing and args.speed is not None:
        raise InputError("--speed", "a racing kernel has speed levels, not one speed: give them with --speeds")
    for flag, value in (("--grip", args.grip), ("--spread", args.spread)):
        if value is not None and not racing:
            raise InputError(flag, f"only a racing kernel (--race or --speeds with two or more levels) takes {flag}")
    given = {name: getattr(args, name) for name in ("cells_per_m", "headings", "modes", "max_steer", "margin",
                                                    "period", "checks", "steering", "grip", "spread")
             if getattr(args, name) is not None}
    if racing:
        levels = {"speeds": args.speeds} if args.speeds is not None else {}
        return KernelParams.race(**given, **levels)
    speed = args.speeds[0] if args.speeds is not None else args.speed
    return KernelParams(**given, **({"speed": speed} if speed is not None else {}))


def build_parser() -> argparse.ArgumentParser:
    from kernels.params import KernelParams

    d = KernelParams()
    p = Parser(prog="viable kernel", description="Viability kernels: build one for a map, check one exhaustively, draw one.")
    sub = p.add_subparsers(dest="action", metavar="{build,check,show}", required=True, parser_class=Parser)

    r = KernelParams.race()
    b = sub.add_parser("build", help="build the kernel of a map", description=(
        "Build the viability kernel of a map: the (cell, heading, steering) states from which some "
        "steering mode keeps the car on the track forever, at constant speed.  The paper's kernel: "
        "--no-steering --period 0.1 --checks 2.  A racing kernel (--race, or --speeds with two or more "
        "levels) also holds a speed level, and its modes brake, hold or accelerate a level per period; "
        f"its defaults differ: --modes {r.modes} --checks {r.checks}, levels "
        f"{','.join(f'{v:g}' for v in r.speeds)} m/s."))
    add_map_argument(b)
    b.add_argument("-o", "--output", required=True, metavar="M.kernel",
                   help="kernel file to write (not written if no start state is safe)")
    b.add_argument("--cells-per-m", type=positive_int, default=None, metavar="N",
                   help=f"cells per metre (default {d.cells_per_m})")
    b.add_argument("--headings", type=positive_int, default=None, metavar="N",
                   help=f"heading bins (default {d.headings})")
    b.add_argument("--modes", type=positive_int, default=None, metavar="N",
                   help=f"steering modes spread over +-max-steer (default {d.modes}; racing {r.modes})")
    b.add_argument("--max-steer", type=non_negative_float, default=None, metavar="RAD",
                   help=f"rad (default {d.max_steer})")
    b.add_argument("--speed", type=speed_arg, default=None, metavar="M/S",
                   help=f"the car's constant speed, m/s, at most {MAX_SPEED:g} (default {d.speed})")
    b.add_argument("--race", action="store_true",
                   help=f"a racing kernel: speed levels {','.join(f'{v:g}' for v in r.speeds)} m/s in the state")
    b.add_argument("--speeds", type=speeds_arg, default=None, metavar="V1,V2,...",
                   help="speed levels, m/s, ascending: two or more make a racing kernel, one is --speed")
    b.add_argument("--grip", type=float_arg(0, 1, above=True), default=None, metavar="F",
                   help=f"racing: the share of the tyres' friction a state may corner on (default {r.grip})")
    b.add_argument("--spread", type=float_arg(0, 1), default=None, metavar="F",
                   help=f"racing: transitions also end in kernel states from this share of half a heading bin "
                        f"either side of its centre (default {r.spread}; 0: from the centre only)")
    b.add_argument("--margin", type=non_negative_float, default=None, metavar="M",
                   help=f"m added around the car's footprint (default {d.margin})")
    b.add_argument("--period", type=positive_float, default=None, metavar="S",
                   help=f"s a transition holds its mode (default {d.period}; the paper: 0.1)")
    b.add_argument("--checks", type=positive_int, default=None, metavar="N",
                   help=f"checked points per transition, evenly spaced (default {d.checks}; racing {r.checks})")
    steering = b.add_mutually_exclusive_group()
    steering.add_argument("--steering", dest="steering", action="store_true", default=None,
                          help="track the steering angle in the state: mode changes respect the steering "
                               "rate" + (" (default)" if d.steering else ""))
    steering.add_argument("--no-steering", dest="steering", action="store_false", default=None,
                          help="assume the car holds each mode's angle at once, as the paper does"
                               + ("" if d.steering else " (default)"))
    b.add_argument("--json", action="store_true", help="print one JSON object")

    c = sub.add_parser("check", help="verify a kernel: closed and maximal, exhaustively", description=(
        "Exhaustively verify a kernel file against its map: every safe state has a mode that stays safe "
        "(closed), no removed state has one (maximal), and the file is the greatest such set."))
    c.add_argument("kernel", metavar="M.kernel", help="the kernel file")
    add_map_argument(c, help="the map to check it against (default: the track recorded in the kernel file)")
    c.add_argument("--json", action="store_true", help="print one JSON object")

    s = sub.add_parser("show", help="draw one heading's safe set over the track, or every heading's to rerun",
                       description="Draw the cells where a car at one heading is safe, over the track (--png); "
                                   "or log every heading's safe set to a rerun recording (--rrd).  For a racing "
                                   "kernel --png draws the speed envelope instead: the highest speed the kernel "
                                   "holds safe along the centerline, beside the raceline's speed profile.")
    s.add_argument("kernel", metavar="M.kernel", help="the kernel file")
    s.add_argument("--png", metavar="OUT.png", help="image of one heading's safe set to write, with a title and a "
                   "legend")
    s.add_argument("--rrd", metavar="OUT.rrd", help="rerun recording of every heading's safe set: a 3-D point "
                   "cloud (x, y, heading) and one image per heading on the heading_bin timeline")
    s.add_argument("--heading", type=finite_float, default=0.0, metavar="RAD", help="world heading, rad (default 0)")
    s.add_argument("--steering", type=finite_float, default=0.0, metavar="RAD",
                   help="steering held, rad, for a kernel that tracks it (default 0)")
    s.add_argument("--scale", type=positive_int, default=1, metavar="N", help="pixels per cell (default 1)")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def _kernel_track(kernel_path: str, source):
    """The kernel, the track to check it against and where that came from: --map if given,
    else the track the kernel file records (so no map files are needed), else, for an
    older file without one, the map at the path it was built from."""
    from kernels.file import load_kernel
    from shared.errors import InputError

    if source.map is not None:
        track = load_map(source)
        return load_kernel(kernel_path, track=track), track, map_name(source)
    kernel = load_kernel(kernel_path)
    track = kernel.built_track()
    if track is not None:
        return kernel, track, "the kernel file"
    built_for = kernel.map.path
    if built_for is None and kernel.map.name == "builtin":
        track = load_map(None)
    elif built_for is not None and Path(built_for).is_file():
        track = load_map(built_for)
    else:
        raise InputError(kernel_path, f"an older kernel file without its track, built for map {built_for!r}, "
                                      "which is not there; pass --map, or rebuild it")
    return load_kernel(kernel_path, track=track), track, built_for or "builtin"


def run(args) -> int:
    return {"build": _build, "check": _check, "show": _show}[args.action](args)


def _build(args) -> int:
    from kernels.build import STAGES, build_kernel
    from kernels.file import save_kernel
    from kernels.check import check_start

    writable_file(args.output, "-o")
    source = track_source(args)
    params = build_params(args)
    start = time.perf_counter()
    with progress(len(STAGES) + 2, "kernel") as bar:
        def stage(name: str) -> None:
            bar.set_postfix_str(name)
            bar.update()

        bar.set_postfix_str("map")
        track = load_map(source)
        kernel = build_kernel(track, params, on_stage=stage)
        check_start(kernel, track, args.output, ("lower --speeds or --margin" if params.racing else
                                                 "lower --speed or --margin") + " (nothing written)")
        stage("save")
        size = save_kernel(kernel, args.output)
        bar.update()
    seconds = time.perf_counter() - start
    safe = kernel.safe_states
    result = {"map": map_name(source), "output": args.output, "seconds": round(seconds, 3),
              "cells": kernel.n_cells, "states": kernel.n_states, "k0_states": kernel.build["k0_states"],
              "safe_states": safe, "safe_fraction": round(safe / kernel.n_states, 4),
              "memory_bytes": kernel.memory_bytes, "file_bytes": size, "sweeps": kernel.build["sweeps"],
              "speeds": [float(v) for v in params.speed_levels()], "params": params.to_dict()}
    if params.racing:
        from kernels.envelope import raceline_coverage

        result["transient_margin_m"] = kernel.build["transient_margin_m"]
        coverage = raceline_coverage(kernel, track)
        if coverage["points"]:
            result["raceline_inside"] = coverage["inside"]
    if args.json:
        emit_json(result)
    else:
        speeds = f" at {'/'.join(f'{v:g}' for v in result['speeds'])} m/s" if params.racing else ""
        inside = f", raceline {100 * result['raceline_inside']:.1f} % inside" if "raceline_inside" in result else ""
        print(f"{result['map']}: {safe} of {kernel.n_states} states safe ({100 * result['safe_fraction']:.1f} %)"
              f"{speeds}{inside}, {size / 1e6:.2f} MB, built in {seconds:.2f} s -> {args.output}")
    return 0


def _check(args) -> int:
    from kernels.check import check_kernel

    kernel, track, track_from = _kernel_track(args.kernel, track_source(args))
    result = {"kernel": args.kernel, "map": track.name, "track_from": track_from, **check_kernel(kernel, track)}
    ok = all(result[k] for k in ("closed", "maximal", "greatest", "inside_k0", "table_matches_model"))
    if args.json:
        emit_json(result)
    else:
        print(f"{args.kernel}: closed {result['closed']}, maximal {result['maximal']}, "
              f"greatest {result['greatest']}, inside K0 {result['inside_k0']}, "
              f"table matches the model {result['table_matches_model']} "
              f"({result['safe_states']} of {result['states']} states safe; {result['seconds']} s)")
    return 0 if ok else 1


def _show(args) -> int:
    from kernels.file import load_kernel
    from kernels.show import render
    from shared.atomic import write_atomic
    from shared.errors import InputError

    if not (args.png or args.rrd):
        raise InputError("--png/--rrd", "give at least one output")
    for path, flag in ((args.png, "--png"), (args.rrd, "--rrd")):
        if path:
            writable_file(path, flag)
    kernel = load_kernel(args.kernel)
    result = {"kernel": args.kernel}
    if args.png and kernel.params.racing:
        from kernels.show import envelope_png

        try:
            info = envelope_png(kernel, args.png)
        except OSError as e:
            raise InputError(args.png, f"cannot write the image ({e.strerror or e})") from None
        except ValueError as e:
            raise InputError(args.kernel, str(e)) from None
        result.update(png=args.png, **info)
        if not args.json:
            inside = f", raceline {100 * info['raceline_inside']:.1f} % inside" if info["raceline_points"] else ""
            print(f"{args.png}: speed envelope along the centerline, mean {info['envelope_mean_speed']} m/s{inside}")
    elif args.png:
        image, info = render(kernel, args.heading, args.steering, args.scale)
        try:
            write_atomic(args.png, lambda f: image.save(f, format="PNG"))
        except OSError as e:
            raise InputError(args.png, f"cannot write the image ({e.strerror or e})") from None
        result.update(png=args.png, **info)
        if not args.json:
            print(f"{args.png}: heading bin {info['heading_bin']} ({info['heading']:.3f} rad), "
                  f"{info['safe_cells']} of {info['track_cells']} track cells safe")
    if args.rrd:
        from kernels.show import log_rrd

        info = log_rrd(kernel, args.rrd, args.steering)
        result.update(info)
        if not args.json:
            every = f", every {info['stride']}th cell" if info["stride"] > 1 else ""
            print(f"{args.rrd}: {info['points']} safe (cell, heading) points over {info['headings']} headings{every} "
                  f"(open it with: rerun {args.rrd})")
    if args.json:
        emit_json(result)
    return 0
