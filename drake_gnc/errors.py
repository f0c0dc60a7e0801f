"""The errors users see. Bad input is reported as `error: FILE: KEY: what is wrong` (exit 2);
trouble in flight ends the flight with a report (exit 1); anything else is our bug (exit 3)."""


class InputError(Exception):
    """Bad input in a file the user gave us; the CLI prints it on one line and exits 2."""

    def __init__(self, file, key, message):
        self.file = str(file)
        self.key = str(key)
        self.message = message
        super().__init__(f"{self.file}: {self.key}: {message}")


class NothingToCover(ValueError):
    """The map leaves no room for a coverage path (a property of the user's map, so the
    planner turns it into an InputError; the message says what is missing); other ValueErrors
    are internal errors."""


class TooNarrow(NothingToCover):
    """No corridor of the map is wide enough for the airframe: the message names the widths
    found and the width needed (the planner reports it under the keys that set the width)."""


class FlightError(Exception):
    """Trouble in flight (NaN, divergence, a rotor limit, a collision, a blocked corridor).
    `log` and `wall_s` hold the flight up to it, when the simulation got that far; `t_s` is
    the time of the sample that broke a rule (None when the trouble has no sample)."""

    log = None
    wall_s = 0.0
    t_s = None


class ClusterError(Exception):
    """A campaign's cluster cannot fly its runs (no workers left, a scheduler that does not
    answer); the runs done so far are kept, and the same command resumes (exit 1)."""
