"""The multi-process launcher (one OS process per node)."""
