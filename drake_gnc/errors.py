"""The one error type users see: bad input, reported as `error: FILE: KEY: what is wrong`."""


class InputError(Exception):
    """Bad input in a file the user gave us; the CLI prints it on one line and exits 2."""

    def __init__(self, file, key, message):
        self.file = str(file)
        self.key = str(key)
        self.message = message
        super().__init__(f"{self.file}: {self.key}: {message}")


class FlightError(Exception):
    """Trouble in flight (NaN, divergence, saturation, a crash, a blocked corridor). `log` and
    `wall_s` hold the flight up to it, when the simulation got that far."""

    log = None
    wall_s = 0.0
