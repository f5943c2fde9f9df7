"""`viable track export DIR`: write the built-in track as map_server YAML + PNG + centerline
CSV, for tools that want files (or to see what the default track is)."""

from __future__ import annotations

import argparse

from viable.commands.common import Parser, emit_json, writable_dir


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="viable track", description="Work with tracks: export the built-in one as map_server files.")
    sub = p.add_subparsers(dest="action", metavar="{export}", required=True, parser_class=Parser)
    e = sub.add_parser("export", help="write the built-in track as map_server files",
                       description="Write the built-in track as map_server files: DIR/builtin.yaml, its PNG and "
                                   "its centerline CSV (what --map reads).")
    e.add_argument("directory", metavar="DIR", help="output folder (made if missing)")
    e.add_argument("--json", action="store_true", help="print one JSON object")
    return p


def run(args) -> int:
    from shared.builtin_track import builtin_track, export_builtin

    yaml_path = export_builtin(writable_dir(args.directory))
    track = builtin_track()
    if args.json:
        emit_json({"map": str(yaml_path), "length_m": round(track.length, 3)})
    else:
        print(yaml_path)
    return 0
