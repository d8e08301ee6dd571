"""
Unit conversion factors, defined once for the whole package.

The integer factors keep integer nanosecond arithmetic exact (``stamp_ns // NS_PER_MS``); where a
float is wanted, divide by them (``time_ns / NS_PER_S`` is the correctly rounded quotient).
"""

from __future__ import annotations

from typing import Final

NS_PER_S: Final = 1_000_000_000
NS_PER_MS: Final = 1_000_000
NS_PER_US: Final = 1_000
US_PER_S: Final = 1_000_000
MS_PER_S: Final = 1_000
MM_PER_M: Final = 1_000.0
UM_PER_M: Final = 1_000_000.0
