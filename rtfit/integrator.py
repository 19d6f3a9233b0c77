"""The ``course`` integrator (filled in by the integrator work)."""


def register() -> None:
    """Register the ``course`` integrator for the current Mitsuba variant."""
