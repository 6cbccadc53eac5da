"""Where the benchmarks find the optional shared dev data (BOP datasets).

``CELLPOSE6D_SHARED_DATA`` overrides the default, a ``shared/data`` folder beside the
repository checkout. Benchmarks run as scripts (``python benchmarks/x.py``), so this module
is imported by its bare name.
"""
from __future__ import annotations

import os
from pathlib import Path

SHARED_DATA = Path(os.environ.get("CELLPOSE6D_SHARED_DATA",
                                  Path(__file__).resolve().parents[2] / "shared" / "data"))
YCBV = SHARED_DATA / "ycbv"
