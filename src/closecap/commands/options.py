"""Option values shared by several sub-commands, parsed once with one-line errors."""

from __future__ import annotations

from closecap.errors import InputError


def frame_range(text: str | None) -> range | None:
    """``--frames START:STOP`` as the frame numbers ``range(START, STOP)`` (None: all).

    START >= 0 and STOP > START; anything else is an :class:`InputError` naming the option.
    """
    if text is None or text == "":
        return None
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise InputError(f"bad --frames {text!r}", fix="write START:STOP, e.g. 0:100") from None
    if not 0 <= a < b:
        raise InputError(
            f"bad --frames {text!r}: START must be >= 0 and below STOP",
            fix="write START:STOP, e.g. 0:100",
        )
    return range(a, b)
