"""rtfit's Mitsuba BSDF plugins (filled in by the integrator work)."""


def register() -> None:
    """Register rtfit's BSDF plugins for the current Mitsuba variant."""
