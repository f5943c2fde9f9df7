"""One module per command: build_parser() and run(args) -> exit code."""
