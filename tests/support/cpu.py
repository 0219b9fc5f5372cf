"""What this host's CPU can run: tests of the bf16 fast path engaging need oneDNN's packed
bf16 linears (AVX512-BW/VL/DQ or AVX-NE-CONVERT); on other CPUs the app serves stock and says
why, which `test_smolvla_backend` checks there instead."""

from __future__ import annotations

import pytest

from policy.smolvla.fast.packed import packing_available

PACKED_UNAVAILABLE = packing_available()  # None where packed bf16 linears run

needs_packed_linear = pytest.mark.skipif(
    PACKED_UNAVAILABLE is not None,
    reason=f"the fast path cannot engage on this CPU: {PACKED_UNAVAILABLE}",
)
