"""systemd notifications for the runtime: :class:`~oralscan.drivers.sd_notify.Notifier` lives in
``oralscan.drivers.sd_notify`` (the drivers and the router use it too, and drivers may not import
the runtime); this name keeps the runtime's imports working."""

from oralscan.drivers.sd_notify import Notifier

__all__ = ["Notifier"]
