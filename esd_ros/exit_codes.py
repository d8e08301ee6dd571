"""Exit statuses of the `esd` commands and the node executables (one table)."""

EXIT_SAFE = 0
EXIT_UNSAFE = 1
EXIT_BAD_INPUT = 2        # bad scenario, arguments or bag path; or an unreadable bag
EXIT_RUN_FAILED = 3       # the graph did not connect, stalled, or a node died
EXIT_INTERRUPTED = 130    # SIGINT / SIGTERM: the bag was still closed
