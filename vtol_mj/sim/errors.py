"""The one error type of bad input: a scenario, an override or a vehicle file that cannot be flown."""


class ScenarioError(ValueError):
    """A scenario (or an override, or its vehicle) is invalid; the message is one line: its unprintable
    characters (a newline in a file's key, in a file name) are escaped."""

    def __init__(self, message: str) -> None:
        super().__init__("".join(c if c.isprintable() else repr(c)[1:-1] for c in str(message)))
