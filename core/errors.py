"""The cagecap exception tree.

Every error a user can meet derives from :class:`CagecapError`; messages say what went wrong,
where (file, key path, camera) and, where possible, what to do.  Third-party errors are
translated at the edge with ``raise ... from exc``.
"""

from __future__ import annotations


class CagecapError(Exception):
    """Base of every cagecap error."""


class ConfigError(CagecapError):
    """A rig file or setting is wrong.  ``problems`` lists ``path: message`` strings."""

    def __init__(self, problems: list[str] | str, source: str | None = None):
        if isinstance(problems, str):
            problems = [problems]
        self.problems = list(problems)
        self.source = source
        head = f"{source}: " if source else ""
        if len(self.problems) == 1:
            msg = head + self.problems[0]
        else:
            msg = head + f"{len(self.problems)} problems:\n  " + "\n  ".join(self.problems)
        super().__init__(msg)


class AcquisitionError(CagecapError):
    """A camera or backend failed (open, configure, grab)."""


class SessionError(CagecapError):
    """A recorded session folder is missing, malformed or cannot be written."""


class CalibrationError(CagecapError):
    """Calibration could not be computed from the given input."""


class MessageError(CagecapError):
    """A wire message is malformed or of the wrong version (receivers count and drop it).

    Decoding raises one of the subclasses below where the cause is known, so that a receiver can
    branch on the type (e.g. count a peer of another version apart from garbage), never on the text.
    """


class WireVersionError(MessageError):
    """The header's wire version ``v`` is not the one this cagecap speaks (a peer of another release)."""


class FramingError(MessageError):
    """The multipart framing is wrong: too few or too many frames, a topic that is not ASCII or does
    not match the header's kind, a header that is not a msgpack map, a frame that is not a buffer."""


class UnknownKindError(MessageError):
    """The message kind is not one this cagecap knows."""


class FieldError(MessageError):
    """A header field is missing, of the wrong type or has a value the message does not allow."""


class RangeError(FieldError):
    """An integer field outside what the message allows (e.g. a frame number of 2^63 - 1, a negative count)."""


class NonFiniteError(FieldError):
    """A coordinate or timing that must be finite is NaN or infinite."""


class ArrayError(MessageError):
    """A raw array buffer disagrees with its description (dtype, shape, byte count) or its partners."""


class DetectionError(CagecapError):
    """A frame cannot be processed by the detector (wrong size, type or format)."""


class TrackingError(CagecapError):
    """Reconstruction or tracking failed in a way the caller must handle."""
