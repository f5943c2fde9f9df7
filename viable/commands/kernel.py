"""`viable kernel build|check|show`: build a viability kernel for a map, verify one, draw one."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from viable.commands.common import Parser, add_map_argument, emit_json, load_map, map_name, positive_int, progress


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    from kernels.params import KernelParams

    d = KernelParams()
    p = Parser(prog="viable kernel", description="Viability kernels: build one for a map, check one exhaustively, draw one.")
    sub = p.add_subparsers(dest="action", required=True, parser_class=Parser)

    b = sub.add_parser("build", help="build the kernel of a map", description=(
        "Build the viability kernel of a map: the (cell, heading, steering) states from which some "
        "steering mode keeps the car on the track forever, at constant speed.  The paper's kernel: "
        "--no-steering --period 0.1 --checks 2."))
    add_map_argument(b)
    b.add_argument("-o", "--output", required=True, metavar="M.kernel", help="kernel file to write")
    b.add_argument("--cells-per-m", type=positive_int, default=d.cells_per_m, help=f"default {d.cells_per_m}")
    b.add_argument("--headings", type=positive_int, default=d.headings, help=f"heading bins (default {d.headings})")
    b.add_argument("--modes", type=positive_int, default=d.modes,
                   help=f"steering modes spread over +-max-steer (default {d.modes})")
    b.add_argument("--max-steer", type=_finite, default=d.max_steer, help=f"rad (default {d.max_steer})")
    b.add_argument("--speed", type=_finite, default=d.speed, help=f"m/s (default {d.speed})")
    b.add_argument("--margin", type=_finite, default=d.margin,
                   help=f"m added around the car's footprint (default {d.margin})")
    b.add_argument("--period", type=_finite, default=d.period,
                   help=f"s a transition holds its mode (default {d.period}; the paper: 0.1)")
    b.add_argument("--checks", type=positive_int, default=d.checks,
                   help=f"checked points per transition, evenly spaced (default {d.checks})")
    steering = b.add_mutually_exclusive_group()
    steering.add_argument("--steering", dest="steering", action="store_true", default=d.steering,
                          help="track the steering angle in the state: mode changes respect the steering "
                               "rate" + (" (default)" if d.steering else ""))
    steering.add_argument("--no-steering", dest="steering", action="store_false",
                          help="assume the car holds each mode's angle at once, as the paper does"
                               + ("" if d.steering else " (default)"))
    b.add_argument("--json", action="store_true", help="print one JSON object")

    c = sub.add_parser("check", help="verify a kernel: closed and maximal, exhaustively", description=(
        "Exhaustively verify a kernel file against its map: every safe state has a mode that stays safe "
        "(closed), no removed state has one (maximal), and the file is the greatest such set."))
    c.add_argument("kernel", metavar="M.kernel")
    add_map_argument(c)
    c.add_argument("--json", action="store_true", help="print one JSON object")

    s = sub.add_parser("show", help="draw one heading's safe set over the track, or every heading's to rerun",
                       description="Draw the cells where a car at one heading is safe, over the track (--png); "
                                   "or log every heading's safe set to a rerun recording (--rrd).")
    s.add_argument("kernel", metavar="M.kernel")
    s.add_argument("--png", metavar="OUT.png", help="image of one heading's safe set to write")
    s.add_argument("--rrd", metavar="OUT.rrd", help="rerun recording of every heading's safe set: a 3-D point "
                   "cloud (x, y, heading) and one image per heading on the heading_bin timeline")
    s.add_argument("--heading", type=_finite, default=0.0, help="world heading, rad (default 0)")
    s.add_argument("--steering", type=_finite, default=0.0,
                   help="steering held, rad, for a kernel that tracks it (default 0)")
    s.add_argument("--scale", type=positive_int, default=1, help="pixels per cell (default 1)")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def _kernel_track(kernel_path: str, map_path: str | None):
    """The kernel and the track it must be checked against: --map, else the map it was built for."""
    from kernels.file import load_kernel, read_header
    from shared.builtin_track import builtin_track
    from shared.errors import InputError

    if map_path is not None:
        track = load_map(map_path)
    else:
        header, _, _ = read_header(kernel_path)
        record = header.get("map") if isinstance(header.get("map"), dict) else {}
        built_for = record.get("path")
        if built_for is None and record.get("name") == "builtin":
            track = builtin_track()
        elif isinstance(built_for, str) and Path(built_for).is_file():
            track = load_map(built_for)
        else:
            raise InputError(kernel_path, f"built for map {built_for!r}, which is not there; pass --map")
    return load_kernel(kernel_path, track=track), track


def run(args) -> int:
    return {"build": _build, "check": _check, "show": _show}[args.action](args)


def _build(args) -> int:
    from kernels.build import STAGES, build_kernel
    from kernels.file import save_kernel
    from kernels.params import KernelParams

    params = KernelParams(cells_per_m=args.cells_per_m, headings=args.headings, modes=args.modes,
                          max_steer=args.max_steer, speed=args.speed, margin=args.margin, period=args.period,
                          checks=args.checks, steering=args.steering)
    start = time.perf_counter()
    with progress(len(STAGES) + 2, "kernel") as bar:
        def stage(name: str) -> None:
            bar.set_postfix_str(name)
            bar.update()

        bar.set_postfix_str("map")
        track = load_map(args.map)
        kernel = build_kernel(track, params, on_stage=stage)
        stage("save")
        size = save_kernel(kernel, args.output)
        bar.update()
    seconds = time.perf_counter() - start
    safe = kernel.safe_states
    result = {"map": map_name(args.map), "output": args.output, "seconds": round(seconds, 3),
              "cells": kernel.n_cells, "states": kernel.n_states, "k0_states": kernel.build["k0_states"],
              "safe_states": safe, "safe_fraction": round(safe / kernel.n_states, 4),
              "memory_bytes": kernel.memory_bytes, "file_bytes": size, "sweeps": kernel.build["sweeps"],
              "params": params.to_dict()}
    if args.json:
        emit_json(result)
    else:
        print(f"{result['map']}: {safe} of {kernel.n_states} states safe ({100 * result['safe_fraction']:.1f} %), "
              f"{size / 1e6:.2f} MB, built in {seconds:.2f} s -> {args.output}")
    return 0


def _check(args) -> int:
    from kernels.check import check_kernel

    kernel, track = _kernel_track(args.kernel, args.map)
    result = {"kernel": args.kernel, "map": track.name, **check_kernel(kernel, track)}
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
    from shared.errors import InputError

    if not (args.png or args.rrd):
        raise InputError("--png/--rrd", "give at least one output")
    kernel = load_kernel(args.kernel)
    result = {"kernel": args.kernel}
    if args.png:
        image, info = render(kernel, args.heading, args.steering, args.scale)
        try:
            image.save(args.png, format="PNG")
        except OSError as e:
            raise InputError(args.png, f"cannot write the image ({e.strerror or e})") from None
        result.update(png=args.png, **info)
        if not args.json:
            print(f"{args.png}: heading bin {info['heading_bin']} ({info['heading']:.3f} rad), "
                  f"{info['safe_cells']} of {info['track_cells']} track cells safe")
    if args.rrd:
        from kernels.show import log_rrd

        parent = Path(args.rrd).resolve().parent
        if not parent.is_dir():
            raise InputError(args.rrd, "its folder does not exist")
        info = log_rrd(kernel, args.rrd, args.steering)
        result.update(info)
        if not args.json:
            every = f", every {info['stride']}th cell" if info["stride"] > 1 else ""
            print(f"{args.rrd}: {info['points']} safe (cell, heading) points over {info['headings']} headings{every} "
                  f"(open it with: rerun {args.rrd})")
    if args.json:
        emit_json(result)
    return 0
