"""Options that were removed, and how the configurations recorded before still load.

A recorded configuration (a checkpoint's ``config`` and ``train_config``, a run's
``train_config.json``) may name an option that no longer exists. At the value that did nothing
the key is dropped, so the shipped checkpoints load unchanged; any other value means the run
depended on code that is gone, and it cannot be reproduced: :class:`RetiredOptionError`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ogm_infer.errors import ConfigError


class RetiredOptionError(ConfigError):
    """A recorded configuration sets a removed option to a value other than its inert one."""


def without_retired(d: Any, retired: Mapping[str, Any], where: str) -> Any:
    """``d`` without the ``retired`` keys (each mapped to its inert value); ``d`` itself when it
    is not a mapping, for the caller's reader to refuse."""
    if not isinstance(d, Mapping) or not retired.keys() & d.keys():
        return d
    kept = dict(d)
    for key, inert in retired.items():
        if key in kept:
            value = kept.pop(key)
            if value != inert or isinstance(value, bool) != isinstance(inert, bool):
                raise RetiredOptionError(
                    f"{where}: {key} = {value!r} sets a removed option; only its inert value "
                    f"{inert!r} still loads (the code behind any other is gone)")
    return kept
