"""`esd bench`: performance figures of the filter, the model, the node graph and verify."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import tempfile

from esd_ros.commands.common import EXIT_BAD_INPUT, EXIT_SAFE, error


def command_bench(args: argparse.Namespace) -> int:
    """Measure every figure; print the table, or one JSON object as the last line of stdout."""
    from esd_ros.studies.bench import format_table, run_bench

    def progress(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    if args.work_dir is not None:
        work_dir = Path(args.work_dir)
        if work_dir.exists() and any(work_dir.iterdir()):
            error(f'--work-dir {work_dir}: must be empty or not exist (the runs write bags)')
            return EXIT_BAD_INPUT
        work_dir.mkdir(parents=True, exist_ok=True)
        result = run_bench(quick=args.quick, work_dir=work_dir, progress=progress)
    else:
        with tempfile.TemporaryDirectory(prefix='esd-bench-') as directory:
            result = run_bench(quick=args.quick, work_dir=Path(directory), progress=progress)
    if args.json:
        print(json.dumps(result, sort_keys=True))
    else:
        print(format_table(result))
    return EXIT_SAFE


def register(commands: argparse._SubParsersAction) -> None:
    """
    Add `esd bench`.

    :param commands: the `esd` sub-parsers.
    """
    bench = commands.add_parser(
        'bench', help='performance figures (filter, model tick, lockstep, realtime, verify)',
        description='Measure the safety filter (exact solver vs OSQP), one model tick, the pure '
        'sim, the node graph in lockstep and realtime, command latency in one process and '
        'across processes, and `esd verify` throughput. Medians over repeated runs after a '
        'warm-up. Takes ~2-3 minutes (--quick: well under one). docs/performance.md has the '
        'table and how to read it.',
    )
    bench.add_argument('--json', action='store_true',
                       help='print one JSON object (the last line of stdout)')
    bench.add_argument('--quick', action='store_true',
                       help='short runs: a smoke test of the command, not figures to quote')
    bench.add_argument('--work-dir', default=None,
                       help='keep the bags and node logs of the runs here (default: a temporary '
                       'directory, removed afterwards)')
    bench.set_defaults(handler=command_bench)
