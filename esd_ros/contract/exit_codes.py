"""
Exit statuses of the `esd` commands and the node executables (one table).

A verdict is the strictest that applies: a violation (UNSAFE) wins over every doubt, then
UNVERIFIABLE (the evidence cannot be trusted), then INCOMPLETE (it does not cover the run), then
TASK_NOT_DONE (safe, but the run did not do its job). Only a bag with none of these is SAFE.
"""

EXIT_SAFE = 0
EXIT_UNSAFE = 1
EXIT_BAD_INPUT = 2        # bad scenario, arguments or bag path; or an unreadable bag
EXIT_RUN_FAILED = 3       # the graph did not connect, stalled, went quiet, or a node died
EXIT_INCOMPLETE = 4       # the bag does not cover the run it claims (truncated, gaps, short)
EXIT_UNVERIFIABLE = 5     # non-finite samples, CRC mismatch, conflicting /scenario
EXIT_TASK_NOT_DONE = 6    # safe, but the tip never moved or the cut was not made
EXIT_INTERRUPTED = 130    # SIGINT / SIGTERM: the bag was still closed
