"""Dependency notices about parts this library does not use, dropped before they print.

gymnasium imports gymnasium-robotics (a dependency of safety-gymnasium) through its environment plugins, and
gymnasium-robotics 1.2.2 prints a notice about its Adroit hand environments' rewards to stderr at every import: twice
per process, so once more in every worker process. No Adroit environment is used here. The notice comes from
``farama_notifications``' table, so removing that one entry before gymnasium is imported silences it and nothing
else (gymnasium's own notices stay)."""
from __future__ import annotations

#: The ``farama_notifications`` entries this library drops: package name → why it does not concern us.
UNUSED_NOTICES = {"gymnasium_robotics": "the Adroit hand environments' reward change (no Adroit env is used)"}


def drop_unused_notices() -> list[str]:
    """Remove :data:`UNUSED_NOTICES` from ``farama_notifications``' table; the names removed (none if the package
    is absent or the entries are gone).

    Examples:
        >>> from torchrl_qvirl._dependency_notices import drop_unused_notices
        >>> drop_unused_notices()  # already done when torchrl_qvirl was imported
        []
    """
    try:
        from farama_notifications import notifications
    except ImportError:
        return []
    return [name for name in UNUSED_NOTICES if notifications.pop(name, None) is not None]
