"""How the training-side commands report errors: an :class:`~ogm_infer.errors.OGMError` (bad
input, a bad file, a configuration that contradicts the model) is the caller's to fix, a
one-line message and exit code 2; anything else is a bug of ours and keeps its traceback."""

from __future__ import annotations

import sys
from collections.abc import Callable

from ogm_infer.errors import OGMError


def report_errors(prog: str, run: Callable[[], int]) -> int:
    try:
        return run()
    except OGMError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
