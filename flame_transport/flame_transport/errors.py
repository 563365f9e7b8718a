"""Errors of the federation transport, with Flower error codes for error replies."""


class PayloadError(ValueError):
    """A payload that must not be used: malformed, tampered with, stale or unsafe.

    `code` is the Flower `Error.code` the aggregator puts in the error reply it hands to
    the strategy, so that Flower logs the reason and leaves the update out.
    """

    # Codes beyond Flower's own ErrorCode range, one per cause, stable for log parsing.
    MALFORMED = 100
    CHECKSUM_MISMATCH = 101
    STALE_ROUND = 102
    UNKNOWN_SENDER = 103
    ARRAY_MISMATCH = 104
    NON_FINITE = 105
    UNKNOWN_REFERENCE = 106
    OVERSIZED = 107
    BAD_METRICS = 108
    UNSEALED = 109  # a sealed record that does not open, or one in clear where the fleet seals

    def __init__(self, code: int, reason: str):
        reason = short(reason)
        super().__init__(reason)
        self.code = code
        self.reason = reason


REASON_CHARS = 300  # a peer's text is never written at length: logs, records and verdicts quote this much


def short(text: str, limit: int = REASON_CHARS) -> str:
    """`text` cut to `limit` characters, saying how much was left out, its control characters escaped
    (`\\n`, `\\x1b`, …): a peer's newline must not forge a log line, nor its escape codes a terminal."""
    text = str(text)
    cut = text if len(text) <= limit else f"{text[:limit]}… ({len(text) - limit} more characters)"
    return cut if cut.isprintable() else "".join(c if c.isprintable() else repr(c)[1:-1] for c in cut)


class NodeUnavailable(RuntimeError):
    """A client that vanished (no heartbeat) or refused an instruction."""

    CODE = 110
