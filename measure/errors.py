"""Domain errors. Every user-facing failure is a :class:`MeasureError` whose message is
one line naming the file or key at fault and what is wrong; the CLI prints it alone."""

from __future__ import annotations


class MeasureError(Exception):
    """Base of every error the CLI turns into one clear line (exit status 2 or 1)."""

    exit_code = 2

    def __init__(self, message: str):
        message = " ".join(str(message).split())  # always one line
        super().__init__(message)


class ManifestError(MeasureError):
    """session.toml or a protocol file is missing, malformed or inconsistent."""


class ImageError(MeasureError):
    """An image file cannot be read, is not what it claims, or does not fit the session."""


class StageError(MeasureError):
    """A stage could not produce a result from valid inputs (e.g. no tape found)."""

    exit_code = 1


class TapeNotFound(StageError):
    def __init__(self, image: str, why: str = ""):
        self.image = image
        super().__init__(f"no checker tape found in {image}" + (f": {why}" if why else ""))


class NotConverged(StageError):
    """The posterior sampler did not run for enough autocorrelation times."""

    def __init__(self, tau: float, n_steps: int, message: str = ""):
        self.tau = tau
        self.n_steps = n_steps
        super().__init__(message or f"posterior not converged: chain of {n_steps} steps is "
                         f"{n_steps / max(tau, 1e-12):.0f} autocorrelation times (tau {tau:.1f})")


class ResponseError(StageError):
    """The camera response cannot be recovered from the bracket given."""


class IlluminationError(StageError):
    """Relative illumination cannot be separated from the wall with the images given."""


class PointsError(MeasureError):
    """A point list (stars at known azimuth and altitude) is missing, malformed or too short."""
