"""The depth source interface of the scanner driver, and how sources are found by name.

A :class:`DepthSource` produces depth frames with their capture stamps; the scanner driver
(``oralscan.drivers.scanner.driver``) publishes them as ``sensor_msgs/Image`` 32FC1 with a
matching ``CameraInfo``. Two sources ship with OralScan: replay of a recording
(``replay:FILE``, :mod:`oralscan.drivers.scanner.replay`) and the twin's simulated scanner,
which lives in ``oralscan.sim_twin.scanner`` and is loaded by its ``module:Class`` entry string
(the driver never imports ``sim_twin``).

Plugging in a vendor SDK
------------------------
Write a class (in any installed module, e.g. ``acme_scanner.oralscan_source``) that subclasses
:class:`DepthSource`:

- ``__init__(**kwargs)`` takes string keyword arguments (from ``--source-arg key=value``;
  values that parse as JSON arrive parsed, e.g. ``serial=\"A12\"`` or ``exposure=1.5``);
- ``open()`` connects to the device and starts streaming; raise :class:`SourceError` with a
  clear message if the device is missing;
- ``intrinsics()`` returns the :class:`Intrinsics` (K in pixels, image size, optical frame id)
  after ``open()``; override ``camera_info(stamp_ns)`` if the device reports distortion;
- ``frames()`` yields ``(stamp_ns, depth)`` as frames arrive: ``stamp_ns`` the capture time in
  int ns on the clock the robot's joint states use (convert the SDK's clock once, here),
  ``depth`` (H, W) float32 metres along the optical axis, NaN where there is no return. It may
  block while waiting for the next frame and must return once ``close()`` has been called;
- ``close()`` stops streaming and releases the device (safe to call twice, and from another
  thread while ``frames()`` is blocked).

Then run ``oralscan-scanner-driver --source acme_scanner.oralscan_source:AcmeSource
--source-arg serial=\"A12\"``, or register a short name with :func:`register_source`.
The driver hands frames to its publisher through a one-frame slot, so a source never waits on
the network: when publishing lags, older frames are dropped and counted.
"""

from __future__ import annotations

import abc
import importlib
import json
from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np

from oralscan.drivers import protocol

__all__ = ["SourceError", "Intrinsics", "DepthSource", "register_source", "load_source",
           "parse_source_args"]


class SourceError(RuntimeError):
    """A depth source cannot be found, opened or read; the message says which and why."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth stream.

    Attributes:
        K: (3, 3) camera matrix, pixels. width, height: image size, pixels.
        frame_id: the optical frame (z along the view, x right, y down).
    """

    K: np.ndarray
    width: int
    height: int
    frame_id: str = "scanner"


class DepthSource(abc.ABC):
    """A stream of depth frames with capture stamps; see the module docstring."""

    @abc.abstractmethod
    def open(self) -> None:
        """Connect and start streaming. Raises SourceError (or RecordingError for replay)."""

    @abc.abstractmethod
    def intrinsics(self) -> Intrinsics:
        """The stream's intrinsics (valid after :meth:`open`)."""

    @abc.abstractmethod
    def frames(self) -> Iterator[tuple[int, np.ndarray]]:
        """Yield ``(stamp_ns, depth (H, W) float32 m, NaN = no return)`` until the stream ends
        or :meth:`close` is called."""

    @abc.abstractmethod
    def close(self) -> None:
        """Stop streaming and release resources; idempotent, callable from another thread."""

    def camera_info(self, stamp_ns: int) -> Any:
        """The ``sensor_msgs/CameraInfo`` sent with the frame stamped ``stamp_ns``."""
        intr = self.intrinsics()
        return protocol.camera_info(stamp_ns, intr.K, intr.width, intr.height, intr.frame_id)

    def __enter__(self) -> "DepthSource":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_REGISTRY: dict[str, Callable[..., DepthSource] | str] = {
    "replay": "oralscan.drivers.scanner.replay:ReplaySource",
}
"""Short source names → factory, or the ``module:Class`` path of one (imported when used)."""


def register_source(name: str, factory: Callable[..., DepthSource] | str) -> None:
    """Make ``name:ARG`` resolve to ``factory(ARG, **kwargs)`` in :func:`load_source`;
    ``factory`` may be a ``module:Class`` string, imported on first use."""
    if not name.isidentifier():
        raise ValueError(f"source name {name!r} must be a plain identifier")
    _REGISTRY[name] = factory


def _import_class(spec: str) -> type[DepthSource]:
    module_name, _, class_name = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise SourceError(f"source {spec!r}: cannot import module {module_name!r}: {exc}") from exc
    cls = getattr(module, class_name, None)
    if not (isinstance(cls, type) and issubclass(cls, DepthSource)):
        raise SourceError(f"source {spec!r}: {module_name}.{class_name} is not a DepthSource class")
    return cls


def parse_source_args(items: list[str]) -> dict[str, Any]:
    """``["rate=2.0", "serial=A12"]`` → ``{"rate": 2.0, "serial": "A12"}`` (JSON values where
    they parse, strings otherwise)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.isidentifier():
            raise SourceError(f"source argument {item!r} is not key=value")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def load_source(spec: str, **kwargs: Any) -> DepthSource:
    """Build a source from its entry string.

    ``NAME:ARG`` with a registered NAME (``replay:FILE``) calls that factory with ARG;
    otherwise ``package.module:Class`` imports the module and instantiates the class with
    ``kwargs``.

    Raises:
        SourceError: the spec is malformed, the module or class is missing, or the class is not
            a DepthSource.
    """
    name, sep, rest = spec.partition(":")
    if not sep or not name or not rest:
        raise SourceError(f"source {spec!r} must be NAME:ARG ({sorted(_REGISTRY)}) or module:Class")
    args: tuple[Any, ...] = ()
    factory = _REGISTRY.get(name)
    if factory is None:
        factory = _import_class(spec)
    else:
        args = (rest,)
        if isinstance(factory, str):
            factory = _import_class(factory)
    try:
        return factory(*args, **kwargs)
    except TypeError as exc:
        raise SourceError(f"source {spec!r}: bad arguments {sorted(kwargs)}: {exc}") from exc
