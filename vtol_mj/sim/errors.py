"""The one error type of bad input: a scenario, an override or a vehicle file that cannot be flown."""


class ScenarioError(ValueError):
    """A scenario (or an override, or its vehicle) is invalid; the message is one line."""
